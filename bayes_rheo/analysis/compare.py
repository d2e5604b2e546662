"""Shape versus material: which of mu_s, A, b each sets, and how sure we are.

Everything is computed from posterior draws of a hierarchical fit (``bayes-rheo fit``
with a spec whose hierarchy has shape and material effects) and, for the model
comparison, from fits of the other structures to the same data.

Decision rule: a region of practical equivalence (ROPE), as in Kruschke's HDI+ROPE
rule, applied per parameter theta and per kind of effect. The contrasts of a kind are
the pairs of particle types that differ only in shape (same material) or only in
material (same shape composition); each is ``d = log theta_1 - log theta_2`` and the
ROPE is ``|d| <= log(1 + ROPE)`` (10%). For each kind:

- **present**: some contrast lies outside the ROPE with posterior probability
  >= ``DECISIVE`` (0.95): ``p_present = max_k P(|d_k| > log 1.1)``;
- **absent**: all of its contrasts lie inside the ROPE together with posterior
  probability >= ``DECISIVE``: ``p_absent = P(|d_k| <= log 1.1 for every k)``;
- **undetermined**: neither; the data do not decide.

The verdict per parameter names what is established: ``"shape+material"``,
``"shape"`` or ``"material"`` for the kinds present; ``"neither"`` only when every kind
with a contrast in the data is shown absent; ``"undetermined"`` when no kind is present
and at least one is not shown absent (a weakly identified parameter, whose contrasts
are wide, lands here, never in ``"neither"``). The report says in words what data
would settle an undetermined parameter.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import xarray as xr

from bayes_rheo.analysis.summary import HDI_PROB, convergence
from bayes_rheo.forward.params import FIXED_EXPONENT, FlowParams
from bayes_rheo.io.results import FitResult, ParticleInfo, load, stored_metas
from bayes_rheo.io.spec import PARAMETERS

#: Relative difference below which two particle types count as practically equal.
ROPE = 0.10
#: Posterior probability of a difference beyond the ROPE that counts as an effect.
DECISIVE = 0.95
#: The verdict of a fit that has not converged (``compare`` without ``--force``).
WITHHELD = "withheld"
#: Pareto k above which a PSIS-LOO term is unreliable (Vehtari et al.).
PARETO_K_MAX = 0.7
RULE = (
    f"per kind of effect: present if some contrast differs by more than {ROPE:.0%} with "
    f"P >= {DECISIVE}; absent if every contrast lies within {ROPE:.0%} with P >= "
    f"{DECISIVE}; otherwise undetermined"
)


def particle_info(dt: xr.DataTree | FitResult) -> dict[str, ParticleInfo]:
    """Material and shape composition of every particle type in a result."""
    return FitResult.of(dt).particles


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


def _contrast_draws(dt: xr.DataTree) -> list[tuple[dict, str, np.ndarray]]:
    """(pair, parameter, draws of d = log theta_a - log theta_b) for every contrast."""
    post = dt["posterior"]
    out = []
    for pair in contrast_pairs(particle_info(dt)):
        for name in PARAMETERS:
            if name in post.data_vars:
                diff = _log_combo(post, name, pair["a"]) - _log_combo(post, name, pair["b"])
                out.append((pair, name, np.ravel(diff.values)))
    return out


def contrasts(dt: xr.DataTree) -> list[dict]:
    """Posterior of every contrast for mu_s, A, b (ratio theta_a / theta_b)."""
    rows = []
    rope = np.log1p(ROPE)
    for pair, name, diff in _contrast_draws(dt):
        lo, hi = _hdi(np.exp(diff))
        rows.append(
            {
                "parameter": name,
                "contrast": pair["name"],
                "kind": pair["kind"],
                "ratio_mean": float(np.mean(np.exp(diff))),
                "ratio_hdi_low": lo,
                "ratio_hdi_high": hi,
                "p_beyond_rope": float(np.mean(np.abs(diff) > rope)),
                "p_inside_rope": float(np.mean(np.abs(diff) <= rope)),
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


def effect_state(p_present: float, p_absent: float) -> str:
    """``"present"``, ``"absent"`` or ``"undetermined"`` by the ROPE rule."""
    if p_present >= DECISIVE:
        return "present"
    if p_absent >= DECISIVE:
        return "absent"
    return "undetermined"


def verdict(dt: xr.DataTree) -> dict[str, dict]:
    """Apply the rule: per parameter, each kind's state, its probabilities, and the word.

    Returns
    -------
    dict
        ``{param: {"verdict": word, "effects": {kind: {"state", "p_present",
        "p_absent", "contrasts"}}}}``; a kind with no contrast in the data is left out
        of ``effects``.
    """
    rope = np.log1p(ROPE)
    by_param: dict[str, dict[str, list[np.ndarray]]] = {}
    for pair, name, diff in _contrast_draws(dt):
        by_param.setdefault(name, {}).setdefault(pair["kind"], []).append(diff)
    out = {}
    for name in PARAMETERS:
        if name not in by_param:
            continue
        effects = {}
        for kind, diffs in by_param[name].items():
            d = np.abs(np.stack(diffs))  # (contrast, draw)
            p_present = float(np.max(np.mean(d > rope, axis=1)))
            p_absent = float(np.mean(np.all(d <= rope, axis=0)))
            effects[kind] = {
                "state": effect_state(p_present, p_absent),
                "p_present": p_present,
                "p_absent": p_absent,
                "contrasts": len(diffs),
            }
        present = [
            k for k in ("shape", "material") if effects.get(k, {}).get("state") == "present"
        ]
        if present:
            word = "+".join(present)
        elif all(e["state"] == "absent" for e in effects.values()):
            word = "neither"
        else:
            word = "undetermined"
        out[name] = {"verdict": word, "effects": effects}
    return out


def yielded_width(dt: xr.DataTree) -> dict[str, float]:
    """Posterior median width of the layer where mu > mu_s, in grains, per dataset.

    From the stress profile of Eq. 9 with each draw's S0, tau0, r0, P and its particle
    type's mu_s; empty when the result does not carry them.
    """
    post = dt["posterior"]
    if not all(v in post.data_vars for v in ("S0", "tau0", "r0", "P", "mu_s")):
        return {}
    from bayes_rheo.forward.physics import shear_stress

    out = {}
    for meta in stored_metas(dt).values():
        name, cell, d = meta["dataset"], meta["cell"], meta["d"]
        if name not in post["S0"].coords["dataset"]:
            continue
        r = np.linspace(cell["R_i"], cell["R_o"], 400)[:, None]

        def draws(var, **where):
            return np.ravel(post[var].sel(**where).values)[None, :]

        tau = shear_stress(
            r,
            R_i=cell["R_i"],
            S0=draws("S0", dataset=name),
            tau0=draws("tau0", dataset=name),
            r0=draws("r0", dataset=name),
        )
        yielded = tau / draws("P", dataset=name) > draws("mu_s", particle=meta["particle"])
        width = yielded.mean(axis=0) * (cell["R_o"] - cell["R_i"]) / d
        out[name] = float(np.median(width))
    return out


def what_would_settle(name: str, dt: xr.DataTree) -> str:
    """In words, what data would decide an undetermined parameter."""
    if name == "b":
        widths = yielded_width(dt)
        post = dt["posterior"]
        local = "local_wall" in post.coords and post.sizes["local_wall"] > 0
        if widths and max(widths.values()) < 3.0 and not local:
            return (
                "the flows are creeping: mu > mu_s over at most "
                f"{max(widths.values()):.1f} grains at the inner wall in any dataset "
                "(posterior median), and no inner wall flows at its local fluidity (each is "
                "held below it, a fluidity of its own that b does not enter); b needs runs "
                "whose wall yields and flows, sheared fast enough (or stress controlled) "
                "that the wall's inertial number reaches ~0.01, or mu > mu_s over several "
                "grains"
            )
        return (
            "b is set by the flowing layer (mu > mu_s); more datasets per type with a "
            "wider flowing layer, or v(r) measured more precisely there, would decide it"
        )
    if name == "nu":
        return (
            "nu sets how fast the cooperative length grows toward yield; v(r) over a wider "
            "range of |mu - mu_s| (runs at several wall stress ratios, or v tracked further "
            "into the creeping zone) would decide it"
        )
    if name == "A":
        return (
            "A sets the decay length of v(r) into the creeping zone; v(r) tracked over "
            "more decades of that decay, or more datasets per type at other pressures, "
            "would decide it"
        )
    return (
        "mu_s is set by where the flow turns from flowing to creeping; datasets per type "
        "at other wall stress ratios, or a more precise slow-run mu_s, would decide it"
    )


def exponent_verdict(dt: xr.DataTree) -> dict | None:
    """Judge the free exponent against Eq. 7's 1/2 by the ROPE rule; None if nu is not free.

    Per particle type, ``d = log(nu / (1/2))``: **present** (nu departs from 1/2) when
    ``P(|d| > log 1.1) >= DECISIVE``, **absent** (1/2 holds to within 10%) when ``P(|d|
    <= log 1.1) >= DECISIVE``, else **undetermined**. The word over all types:
    ``"present"`` if any type's departure is, ``"absent"`` if every type's 1/2 holds,
    else ``"undetermined"``; the population value (the hierarchy's intercept) gets its
    own state.

    Returns
    -------
    dict or None
        ``{"verdict", "rule", "particles": {type: {"state", "p_present", "p_absent",
        "mean", "hdi_low", "hdi_high"}}, "population": {...} or None}``.
    """
    post = dt["posterior"]
    if "nu" not in post.data_vars:
        return None
    rope = np.log1p(ROPE)

    def judged(x) -> dict:
        x = np.ravel(x)
        d = np.abs(np.log(x / FIXED_EXPONENT))
        p_present, p_absent = float(np.mean(d > rope)), float(np.mean(d <= rope))
        lo, hi = _hdi(x)
        return {
            "state": effect_state(p_present, p_absent),
            "p_present": p_present,
            "p_absent": p_absent,
            "mean": float(x.mean()),
            "hdi_low": lo,
            "hdi_high": hi,
        }

    particles = {
        str(p): judged(post["nu"].sel(particle=p).values)
        for p in post["nu"].coords["particle"].values
    }
    states = [row["state"] for row in particles.values()]
    if "present" in states:
        word = "present"
    elif all(state == "absent" for state in states):
        word = "absent"
    else:
        word = "undetermined"
    population = judged(post["nu_population"].values) if "nu_population" in post else None
    return {
        "verdict": word,
        "rule": (
            f"nu against 1/2: present if it departs from 1/2 by more than {ROPE:.0%} with P >= "
            f"{DECISIVE}; absent if it lies within {ROPE:.0%} of 1/2 with P >= {DECISIVE}; "
            "otherwise undetermined"
        ),
        "particles": particles,
        "population": population,
    }


def format_exponent_verdict(ev: dict) -> list[str]:
    """Lines of :func:`exponent_verdict` for the text report."""
    meaning = {
        "present": "the data put nu away from 1/2",
        "absent": "the data hold nu at 1/2",
        "undetermined": "the data do not decide whether nu is 1/2",
    }
    lines = [f"exponent of the cooperative length ({ev['rule']}):"]
    lines.append(f"  nu vs 1/2: {ev['verdict']} ({meaning[ev['verdict']]})")
    rows = dict(ev["particles"])
    if ev["population"] is not None:
        rows = {"(population)": ev["population"], **rows}
    for name, r in rows.items():
        lines.append(
            f"  {name:<22} nu {r['mean']:.3f} [{r['hdi_low']:.3f}, {r['hdi_high']:.3f}]  "
            f"{r['state']} (P present {r['p_present']:.2f}, absent {r['p_absent']:.2f})"
        )
    if ev["verdict"] == "undetermined":
        lines.append(f"  nu is undetermined against 1/2: {what_would_settle('nu', None)}")
    return lines


def format_verdict(v: dict[str, dict], dt: xr.DataTree | None = None) -> str:
    """One line per parameter: the word, each kind's state and probabilities.

    An undetermined parameter also gets what would settle it (from ``dt`` if given).
    """
    lines = []
    for name, row in v.items():
        cells = [
            f"{kind} {e['state']} (P present {e['p_present']:.2f}, absent {e['p_absent']:.2f})"
            for kind, e in row["effects"].items()
        ]
        lines.append(f"{name}: {row['verdict']}  [" + "; ".join(cells) + "]")
        if row["verdict"] == "undetermined" and dt is not None:
            lines.append(f"    {name} is undetermined: {what_would_settle(name, dt)}")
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
                    "n_bad_k": int(np.sum(k > PARETO_K_MAX)),
                    "n": int(k.size),
                }
            )
        out[level] = sorted(rows, key=lambda r: -r["elpd"])
    return out


#: An elpd difference beyond this many of its standard errors is a preference.
PREFERENCE_SE = 2.0
#: Share of a level's points with Pareto k > PARETO_K_MAX above which its LOO is not read.
UNRELIABLE_SHARE = 0.01


def rheology_label(spec) -> str:
    """Name the rheology a spec fits, in words."""
    if spec.rheology == "local":
        return "local"
    return "cooperative, nu free" if spec.exponent == "free" else "cooperative (nu = 1/2)"


def rheology_preference(fits: dict[str, xr.DataTree]) -> dict | None:
    """Which rheology the data prefer by PSIS-LOO, and how sure, in a plain sentence.

    One fit per rheology (:func:`rheology_label`), the first of ``fits`` that has it (the
    fitted result comes first), compared by :func:`loo_comparison` among themselves. The
    best is preferred over the next when their elpd differs by more than
    ``PREFERENCE_SE`` standard errors of the difference; else the data cannot tell them
    apart; a level where more than ``UNRELIABLE_SHARE`` of the points have Pareto k >
    ``PARETO_K_MAX`` is not read as a preference (the eight bundled datasets, each
    left out whole, are such a level). Leaving out whole datasets comes first (the rings
    of a profile share its nuisance parameters); the ring level is reported beside it.
    None when fewer than two rheologies are among ``fits``.

    Returns
    -------
    dict or None
        ``{"models": {label: fit name}, "loo": loo_comparison(...), "sentence": str}``.
    """
    chosen: dict[str, str] = {}
    for name, dt in fits.items():
        chosen.setdefault(rheology_label(FitResult.of(dt).spec), name)
    if len(chosen) < 2:
        return None
    label_of = {name: label for label, name in chosen.items()}
    loo = loo_comparison({label_of[name]: fits[name] for name in chosen.values()})

    def clause(rows: list[dict]) -> str:
        best, second = rows[0], rows[1]
        diff, se = second["elpd_diff"], second["dse"]
        bad = sum(r["n_bad_k"] for r in rows)
        total = sum(r["n"] for r in rows)
        if bad > UNRELIABLE_SHARE * total:
            return (
                f"cannot be compared: PSIS-LOO is unreliable there (Pareto k > {PARETO_K_MAX} "
                f"for {bad} of {total} points; {best['model']} leads {second['model']} by "
                f"{diff:.1f} +/- {se:.1f} in elpd, not to be read as a preference)"
            )
        if diff > PREFERENCE_SE * se:
            return (
                f"prefer {best['model']} over {second['model']} by {diff:.1f} +/- {se:.1f} "
                f"in elpd ({diff / se:.1f} se)"
            )
        return (
            f"cannot tell {best['model']} from {second['model']} apart ({diff:.1f} +/- "
            f"{se:.1f} in elpd, within {PREFERENCE_SE:g} se)"
        )

    sentence = f"Leaving out one dataset at a time, the data {clause(loo['datasets'])}"
    sentence += f"; leaving out one ring at a time, they {clause(loo['rings'])}."
    if "cooperative, nu free" in chosen:
        sentence += " Whether nu is 1/2 is the exponent verdict's (its posterior against 1/2)."
    return {"models": chosen, "loo": loo, "sentence": sentence}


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
    from bayes_rheo.analysis.derived import solve_draw
    from bayes_rheo.forward.grid import Grid

    spec = FitResult.of(dt).spec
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
        lo, hi = np.quantile(x, [(1 - HDI_PROB) / 2, (1 + HDI_PROB) / 2])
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


def rival_fits(paths, result: FitResult) -> dict[str, xr.DataTree]:
    """Load fits of other specs to the same data (``compare --against``), by model name.

    A name the result or an earlier path already has is followed by the path.
    """
    taken = {result.tree.attrs.get("model_name")}
    others = {}
    for path in map(Path, paths):
        other = load(path)
        key = other.attrs.get("model_name", path.stem)
        if key in others or key in taken:
            key = f"{key} ({path})"
        others[key] = other
    return others


def pooling_notes(result: FitResult, where) -> list[str]:
    """Say so when mu_s was fitted without a hierarchy: contrasts are then between types."""
    if {"sigma_shape_mu_s", "mu_s_population"} & set(result.tree["posterior"].data_vars):
        return []
    return [
        f"note: {where} was fitted without a hierarchy on mu_s; contrasts are between "
        "independently fitted particle types"
    ]


def report(
    dt: xr.DataTree,
    others: dict[str, xr.DataTree] | None = None,
    datasets=None,
    force: bool = False,
) -> dict:
    """Everything ``bayes-rheo compare`` prints, as a JSON-ready dict.

    A fit that has not converged (:func:`bayes_rheo.analysis.summary.convergence`) gets
    no verdict: every parameter's verdict is ``"withheld"`` and ``"converged": false``
    with the reasons. With ``force`` the verdict is computed anyway and the report is
    marked ``"unreliable": true``.

    Parameters
    ----------
    dt : DataTree
        The hierarchical fit the verdict is read from.
    others : dict, optional
        Fits of other specs to the same data, by name, for the LOO comparison.
    datasets : sequence of Dataset, optional
        The fitted datasets; with them, each unseen type also gets its predicted
        v(r) (:func:`predict_new_type_speed`).
    force : bool
        Give the verdict of an unconverged fit, marked unreliable.
    """
    checked = convergence(dt)
    rows = contrasts(dt)
    v = verdict(dt)
    if not checked["converged"] and not force:
        v = {k: {"verdict": WITHHELD, "effects": r["effects"]} for k, r in v.items()}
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
        "converged": checked["converged"],
        "reasons": checked["reasons"],
        "unreliable": not checked["converged"],
        "verdict": {k: r["verdict"] for k, r in v.items()},
        "effects": {k: r["effects"] for k, r in v.items()},
        "undetermined": {
            k: what_would_settle(k, dt) for k, r in v.items() if r["verdict"] == "undetermined"
        },
        "rule": RULE,
        "group_scales": group_scales(dt),
        "contrasts": rows,
        "predictions": predictions,
        "loo": None,
    }
    exponent = exponent_verdict(dt)
    if exponent is not None:  # a fit with the cooperative length's exponent free
        if not checked["converged"] and not force:
            exponent["verdict"] = WITHHELD
        out["exponent"] = exponent
    if others:
        name = dt.attrs.get("model_name", "result")
        out["loo"] = loo_comparison({name: dt, **others})
        rheology = rheology_preference({name: dt, **others})
        if rheology is not None:
            out["rheology"] = rheology
    return out


def format_report(rep: dict) -> str:
    """Human-readable tables of :func:`report`."""
    lines = []
    if not rep["converged"]:
        lines += ["the fit has not converged:"] + [f"  {r}" for r in rep["reasons"]]
        withheld = all(w == WITHHELD for w in rep["verdict"].values())
        lines.append(
            "verdict withheld: refit with longer chains (or pass --force to see it, "
            "marked unreliable)"
            if withheld
            else "UNRELIABLE: every line below comes from an unconverged fit"
        )
        lines.append("")
    lines.append("verdict (" + rep["rule"] + "):")
    for name, word in rep["verdict"].items():
        cells = [
            f"{kind} {e['state']} (P present {e['p_present']:.2f}, absent {e['p_absent']:.2f})"
            for kind, e in rep["effects"][name].items()
        ]
        if word == WITHHELD:
            cells = []
        lines.append(f"  {name}: {word}" + (f"  [{'; '.join(cells)}]" if cells else ""))
    for name, why in rep["undetermined"].items():
        lines.append(f"  {name} is undetermined: {why}")
    lines.append("")
    if rep.get("exponent"):
        if rep["exponent"]["verdict"] == WITHHELD:
            lines += ["exponent of the cooperative length: nu vs 1/2 withheld", ""]
        else:
            lines += [*format_exponent_verdict(rep["exponent"]), ""]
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
    lines.append(
        f"{'param':<6} {'contrast':<44} {'ratio':>7} {f'{HDI_PROB:.0%} HDI':>17} "
        f"{f'P(>{ROPE:.0%})':>8} {f'P(<{ROPE:.0%})':>8}"
    )
    for r in rep["contrasts"]:
        lines.append(
            f"{r['parameter']:<6} {r['contrast']:<44} {r['ratio_mean']:>7.3f} "
            f"{f'[{r["ratio_hdi_low"]:.3f}, {r["ratio_hdi_high"]:.3f}]':>17} "
            f"{r['p_beyond_rope']:>8.2f} {r['p_inside_rope']:>8.2f}"
        )
    if rep["predictions"]:
        lines += [
            "",
            f"particle types not in the data (posterior predictive, mean [{HDI_PROB:.0%} HDI]):",
        ]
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
                f"{f'k>{PARETO_K_MAX}':>6}"
            )
            for r in rows:
                lines.append(
                    f"  {r['model']:<{w}} {r['elpd']:>10.1f} {r['se']:>7.1f} "
                    f"{r.get('elpd_diff', 0.0):>8.1f} {r.get('dse', 0.0):>7.1f} "
                    f"{r.get('weight', 1.0):>7.2f} {r['n_bad_k']:>3}/{r['n']}"
                )
    if rep.get("rheology"):
        models = "; ".join(rep["rheology"]["models"])
        lines += ["", f"which rheology (PSIS-LOO among {models}):"]
        lines.append("  " + rep["rheology"]["sentence"])
    if rep["unreliable"] and not all(w == WITHHELD for w in rep["verdict"].values()):
        start = lines.index("verdict (" + rep["rule"] + "):")
        lines[start:] = [
            f"UNRELIABLE | {line}" if line.strip() else line for line in lines[start:]
        ]
    return "\n".join(lines)

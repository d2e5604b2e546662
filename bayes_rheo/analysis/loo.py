"""Model comparison by PSIS-LOO across fits of the same data, and which rheology it prefers.

Leaving out one ring at a time (pointwise) and one whole dataset at a time (its rings
share the dataset's latent nuisance parameters, so the second is the honest count of
independent evidence); ArviZ computes each fit's LOO, the differences and the stacking
weights are computed here from the pointwise elpd. Where PSIS cannot leave whole
datasets out, :func:`exact_rows` makes the dataset level from exact leave-one-dataset-out
terms instead (their estimator: :mod:`bayes_rheo.analysis.lodo`).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping

import numpy as np
import xarray as xr

from bayes_rheo.io.results import StoredResult

#: Pareto k above which a PSIS-LOO term is unreliable at any number of draws S (Vehtari
#: et al. 2024); a fit of S draws is held to min(1 - 1/log10 S, 0.7), ArviZ's ``good_k``.
PARETO_K_MAX = 0.7
#: Share of a level's points with Pareto k above it above which its LOO is not read.
UNRELIABLE_SHARE = 0.01
#: An elpd difference beyond this many of its standard errors is a preference.
PREFERENCE_SE = 2.0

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
        # a draw where a measurement has no finite log-likelihood has none for its dataset
        da = ll[var].assign_coords({dim: labels}).groupby(dim).sum(skipna=False)
        total = total + da.rename({dim: "dataset"}).reindex(dataset=names, fill_value=0.0)
    return total.rename("dataset_log_lik")


def loo_comparison(results: dict[str, xr.DataTree], rings: Mapping | None = None) -> dict:
    """PSIS-LOO across fits of the same data: rings pointwise and whole datasets.

    ArviZ computes each fit's PSIS-LOO; the differences, their standard errors and the
    stacking weights are computed here from the pointwise elpd (ArviZ's stacking
    exponentiates raw pointwise elpd, which overflows for whole datasets).

    Parameters
    ----------
    results : dict of str to DataTree
        Fits by model name (each with a ``log_likelihood`` group).
    rings : mapping of str to ELPDData, optional
        Ring-level LOO of some of the fits by name, in place of plain PSIS-LOO (the
        moment-matched one of :func:`bayes_rheo.inference.moment_match.ring_loo`); a
        row then counts the rings matched (``matched``) and its Pareto k are those
        after matching.

    Returns
    -------
    dict
        ``{"rings": [...], "datasets": [...]}``, rows sorted best first with
        ``model, elpd, se, elpd_diff, dse, weight, p_loo, pareto_k_max, n_bad_k, n,
        matched, reliable, good_k``; ``n_bad_k`` counts the points with Pareto k above
        the fit's ``good_k`` (ArviZ's: min(1 - 1/log10 S, ``PARETO_K_MAX``) for S
        draws). At a level where more than ``UNRELIABLE_SHARE`` of all the points have
        Pareto k above it, ``reliable`` is false and ``weight`` is None (no stacking
        weights from a PSIS that cannot leave those points out).

    Raises
    ------
    ValueError
        Where the fits are not of the same data (their ``data_hash``).
    """
    import arviz as az

    _same_data(results)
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
                given = (rings or {}).get(name) if level == "rings" else None
                loos[name] = az.loo(d, var_name=var, pointwise=True) if given is None else given
        rows = []
        names = list(loos)
        points = np.array([np.ravel(loos[n].elpd_i) for n in names])
        totals = points.sum(axis=1)
        # a fit whose log-likelihood is not finite everywhere has no elpd: never the best
        best = int(np.argmax(np.where(np.isfinite(totals), totals, -np.inf)))
        weights = _stacking_weights(points)
        for i, name in enumerate(names):
            res = loos[name]
            k = np.asarray(res.pareto_k)
            good_k = float(getattr(res, "good_k", None) or PARETO_K_MAX)
            before = getattr(res, "influence_pareto_k", None)
            # matched: the points above the threshold whose k matching brought down
            matched = (
                0 if before is None else int(np.sum((np.asarray(before) > good_k) & (k < before)))
            )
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
                    "n_bad_k": int(np.sum(k > good_k)),
                    "good_k": good_k,
                    "n": int(k.size),
                    "matched": matched,
                }
            )
        # where PSIS cannot leave the points out, its weights are not printed as if usable
        reliable = sum(r["n_bad_k"] for r in rows) <= UNRELIABLE_SHARE * sum(r["n"] for r in rows)
        for row in rows:
            row["reliable"] = reliable
            if not reliable:
                row["weight"] = None
        out[level] = sorted(rows, key=_best_first)
    return out


def exact_rows(terms: Mapping[str, Mapping[str, Mapping]]) -> list[dict]:
    """Return the dataset level of a comparison from exact LODO terms, rows best first.

    Parameters
    ----------
    terms : mapping
        ``{model: {dataset: {"elpd", "mcse", "ess", ...}}}``, every model over the same
        datasets (:func:`bayes_rheo.analysis.lodo.heldout_term`).

    Returns
    -------
    list of dict
        Rows as :func:`loo_comparison` gives them (``model,
        elpd, se, elpd_diff, dse, weight, n``; the se and dse over datasets, as there),
        with ``exact: True``, ``reliable: True`` (no Pareto k: the datasets were left
        out), ``mcse`` (the Monte Carlo error of the model's total elpd, the
        per-dataset errors in quadrature), ``ess_min`` and the per-dataset ``terms``.
        Stacking weights (:func:`_stacking_weights`) from the
        exact per-dataset elpd.
    """
    names = list(terms)
    datasets = list(next(iter(terms.values())))
    for name in names:
        if sorted(terms[name]) != sorted(datasets):
            raise ValueError(
                f"exact LODO terms of {name} cover {sorted(terms[name])}, expected "
                f"the datasets of {names[0]}: {sorted(datasets)}"
            )
    points = np.array([[terms[m][d]["elpd"] for d in datasets] for m in names])
    totals = points.sum(axis=1)
    best = int(np.argmax(np.where(np.isfinite(totals), totals, -np.inf)))
    finite = np.isfinite(points).all()
    weights = _stacking_weights(points) if finite else np.full(len(names), np.nan)
    rows = []
    for i, name in enumerate(names):
        diff = points[best] - points[i]
        n = len(datasets)
        rows.append(
            {
                "model": name,
                "elpd": float(totals[i]),
                "se": float(np.sqrt(n * np.var(points[i], ddof=1))),  # as ArviZ's
                "elpd_diff": float(diff.sum()),
                "dse": float(np.sqrt(n * np.var(diff))),
                "weight": float(weights[i]) if finite else None,
                "mcse": float(np.sqrt(sum(terms[name][d]["mcse"] ** 2 for d in datasets))),
                "ess_min": float(min(terms[name][d].get("ess", np.nan) for d in datasets)),
                "n": n,
                "n_bad_k": 0,
                "exact": True,
                "reliable": True,
                "terms": {d: dict(terms[name][d]) for d in datasets},
            }
        )
    return sorted(rows, key=_best_first)


def _best_first(row: dict) -> float:
    """Sort key of a row: higher elpd first, a non-finite elpd last."""
    return -row["elpd"] if np.isfinite(row["elpd"]) else np.inf


def _same_data(results: Mapping[str, xr.DataTree]) -> None:
    """Raise unless every fit that records its data's hash records the same one."""
    hashes = {name: dt.attrs.get("data_hash") for name, dt in results.items()}
    known = {name: h for name, h in hashes.items() if h is not None}
    if len(set(known.values())) > 1:
        first, *_ = known
        differ = [name for name, h in known.items() if h != known[first]]
        raise ValueError(
            f"LOO compares fits of the same data: the data_hash of {', '.join(differ)} "
            f"differs from that of {first}; fit each spec to the same datasets"
        )


def rheology_label(spec) -> str:
    """Name the rheology a spec fits, in words."""
    if spec.rheology in ("local", "gradient"):
        return spec.rheology
    return "cooperative, nu free" if spec.exponent == "free" else "cooperative (nu = 1/2)"


def not_told_apart(rows: list[dict]) -> list[str]:
    """Return the fits of a level the data do not set apart from the best, best first.

    The best and every fit whose elpd is within ``PREFERENCE_SE`` standard errors of
    the difference behind it (rows as :func:`loo_comparison` gives them, best first),
    each weighed against the best: one may be set apart and one further behind, with a
    wider se, not. A fit without a finite elpd (ranked last) is among them: nothing
    rules it out.
    """
    best, *others = rows
    return [best["model"]] + [r["model"] for r in others if not _finite(r) or _within(r)]


def set_apart(rows: list[dict]) -> list[dict]:
    """Return the rows the data set apart from the best (finite elpd), best first."""
    return [r for r in rows[1:] if _finite(r) and not _within(r)]


def _finite(row: dict) -> bool:
    return bool(np.isfinite(row["elpd_diff"]) and np.isfinite(row["dse"]))


def _within(row: dict) -> bool:
    return bool(row["elpd_diff"] <= PREFERENCE_SE * row["dse"])


def leading(rows: list[dict]) -> list[dict]:
    """Return the rows a level's answer rests on: those not told apart, the nearest set apart."""
    group = set(not_told_apart(rows))
    return [r for r in rows if r["model"] in group] + set_apart(rows)[:1]


def readable(rows: list[dict]) -> bool:
    """Whether a level's comparison may be read as a preference.

    At most ``UNRELIABLE_SHARE`` of the points of the fits it rests on (:func:`leading`)
    have Pareto k above their threshold (after moment matching where it was done):
    those the data do not set apart from the best (:func:`not_told_apart`) and the
    nearest one they do. A fit further behind does not move the answer: PSIS is, if
    anything, optimistic where k is high, so its own bad points would not bring it
    forward.
    """
    lead = leading(rows)
    return sum(r["n_bad_k"] for r in lead) <= UNRELIABLE_SHARE * sum(r["n"] for r in lead)


def k_threshold_text(rows: list[dict]) -> str:
    """Return the Pareto k threshold of rows in words ("0.7", "0.62-0.7" where S differ)."""
    ks = sorted({round(r.get("good_k", PARETO_K_MAX), 2) for r in rows})
    return f"{ks[0]:g}" if len(ks) == 1 else f"{ks[0]:g}-{ks[-1]:g}"


def _se_ratio(row: dict) -> str:
    return f"{row['elpd_diff'] / row['dse']:.1f}" if row["dse"] > 0 else "inf"


def rheology_preference(
    fits: dict[str, xr.DataTree],
    exact: Mapping[str, Mapping[str, Mapping]] | None = None,
    rings: Mapping | None = None,
) -> dict | None:
    """Which rheology the data prefer by PSIS-LOO, and how sure, in a plain sentence.

    One fit per rheology (:func:`rheology_label`), the first of ``fits`` that has it (the
    fitted result comes first), compared by :func:`loo_comparison` among themselves. The
    best is preferred over the rest when each trails it by more than ``PREFERENCE_SE``
    standard errors of the difference; else the sentence names those it cannot tell
    apart (:func:`not_told_apart`) and the nearest it prefers them over; a level where
    more than ``UNRELIABLE_SHARE`` of the points of the fits that answer rests on have
    Pareto k above their threshold is not read as a preference (:func:`readable`; the
    eight bundled datasets, each left out whole, are such a level). ``rings``: the
    ring-level LOO of the fits by name, moment matched (:func:`loo_comparison`).
    Leaving out whole datasets comes first (the rings of a profile share its nuisance
    parameters); the ring level is reported beside it.
    None when fewer than two rheologies are among ``fits``. With ``exact``, the exact
    leave-one-dataset-out terms by fit name (:func:`exact_rows`),
    the dataset level is read from them instead, and the sentence says so.

    Returns
    -------
    dict or None
        ``{"models": {label: fit name}, "loo": loo_comparison(...), "sentence": str}``
        and, with ``exact``, ``"exact"``: the exact rows of the chosen fits.
    """
    chosen: dict[str, str] = {}
    for name, dt in fits.items():
        chosen.setdefault(rheology_label(StoredResult.of(dt).spec), name)
    if len(chosen) < 2:
        return None
    label_of = {name: label for label, name in chosen.items()}
    by_label = {label_of[name]: rings[name] for name in chosen.values() if name in (rings or {})}
    loo = loo_comparison({label_of[name]: fits[name] for name in chosen.values()}, by_label)

    def clause(rows: list[dict]) -> str:
        group, lead = not_told_apart(rows), leading(rows)
        matched = sum(r.get("matched", 0) for r in lead)
        how = f"; {matched} moment matched" if matched else ""
        best, second = rows[0], rows[1]
        lost = [r["model"] for r in rows if not _finite(r)]
        none = f"; {', '.join(lost)} without a finite elpd, so not ruled out" if lost else ""
        if not readable(rows):
            bad = sum(r["n_bad_k"] for r in lead)
            total = sum(r["n"] for r in lead)
            return (
                f"cannot be compared: PSIS-LOO is unreliable there (Pareto k > "
                f"{k_threshold_text(lead)} for {bad} of the leading fits' {total} "
                f"points{how}; {best['model']} leads {second['model']} by "
                f"{second['elpd_diff']:.1f} +/- {second['dse']:.1f} in elpd, not to be read "
                f"as a preference{none})"
            )
        if len(group) == 1:
            return (
                f"prefer {best['model']} over {second['model']} by "
                f"{second['elpd_diff']:.1f} +/- {second['dse']:.1f} in elpd "
                f"({_se_ratio(second)} se{how})"
            )
        named = [m for m in group if m not in lost]
        last = next(r for r in rows if r["model"] == named[-1])
        within = (
            f" ({last['model']} {last['elpd_diff']:.1f} +/- {last['dse']:.1f} behind, "
            f"within {PREFERENCE_SE:g} se{how}{none})"
            if len(named) > 1
            else f" ({'; '.join(p.removeprefix('; ') for p in (none, how) if p)})"
        )
        tied = f"cannot tell {', '.join(group[:-1])} from {group[-1]} apart{within}"
        apart = set_apart(rows)
        if not apart:
            return tied
        out = apart[0]
        # "prefer them over" only where it trails every one of them
        over = "prefer them over" if rows.index(out) > rows.index(last) else "set apart"
        return (
            f"{tied}, and {over} {out['model']} ({out['elpd_diff']:.1f} +/- "
            f"{out['dse']:.1f} behind {best['model']}, {_se_ratio(out)} se)"
        )

    rows = loo["datasets"]
    out = {"models": chosen, "loo": loo}
    if exact is not None and all(name in exact for name in chosen.values()):
        rows = exact_rows({label_of[name]: exact[name] for name in chosen.values()})
        out["exact"] = rows
    how = " (exact: one refit per dataset)" if "exact" in out else ""
    sentence = f"Leaving out one dataset at a time{how}, the data {clause(rows)}"
    sentence += f"; leaving out one ring at a time, they {clause(loo['rings'])}."
    if "cooperative, nu free" in chosen:
        sentence += " Whether nu is 1/2 is the exponent verdict's (its posterior against 1/2)."
    return {**out, "sentence": sentence}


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

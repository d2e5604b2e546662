"""The shape-versus-material comparison as an object: its verdict, tables and text.

:func:`bayes_rheo.analysis.compare.report` returns a :class:`CompareReport`: the
JSON-ready dict ``bayes-rheo compare --format json`` prints (it is that dict, so
``report["verdict"]`` and ``json.dumps(report)`` work as before), with the contrasts,
group scales and predictions as pandas DataFrames, the notes a reader needs beside it,
its plain-text tables (``str``) and an HTML view for notebooks.
"""

from __future__ import annotations

import html
import json
from collections.abc import Mapping

import pandas as pd
import xarray as xr

from bayes_rheo.analysis.compare import (
    ROPE,
    RULE,
    WITHHELD,
    contrasts,
    exponent_verdict,
    group_scales,
    hdi,
    verdict,
)
from bayes_rheo.analysis.design import design, format_design
from bayes_rheo.analysis.discriminate import SE_MULTIPLE, discriminate, format_discrimination
from bayes_rheo.analysis.discriminate import model_name as _model_name
from bayes_rheo.analysis.lodo import MIN_ESS
from bayes_rheo.analysis.loo import (
    exact_rows,
    k_threshold_text,
    loo_comparison,
    readable,
    rheology_preference,
)
from bayes_rheo.analysis.new_types import predict_new_type, speed_summary, unseen_types
from bayes_rheo.analysis.summary import HDI_PROB, convergence
from bayes_rheo.analysis.undetermined import what_would_settle
from bayes_rheo.io.results import StoredResult
from bayes_rheo.io.spec import PARAMETERS


class _Report(dict):
    """A JSON-ready dict as the command line prints it, with notes, text and HTML."""

    def __init__(self, data: Mapping, notes: tuple[str, ...] = ()):
        super().__init__(data)
        self.notes = tuple(notes)

    def to_json(self) -> str:
        """Return the JSON the command line prints with ``--format json``."""
        return json.dumps(self, indent=2)

    def _repr_html_(self) -> str:
        notes = "".join(f"<p>{html.escape(n)}</p>" for n in self.notes)
        return f"<pre>{html.escape(str(self))}</pre>{notes}"


class CompareReport(_Report):
    """The comparison of a hierarchical fit: which of mu_s, A, b shape and material set.

    A ``dict`` of JSON-ready values (keys ``converged``, ``reasons``, ``unreliable``,
    ``verdict``, ``effects``, ``undetermined``, ``rule``, ``group_scales``,
    ``contrasts``, ``predictions``, ``loo``, ``lodo`` (exact leave-one-dataset-out rows,
    or None) and, where present, ``exponent`` and ``rheology``), read by name through
    the properties below.

    Attributes
    ----------
    notes : tuple of str
        What the reader needs beside the tables (e.g. a fit without a hierarchy on
        mu_s, whose contrasts are between independently fitted types).
    """

    @property
    def verdict(self) -> dict[str, str]:
        """Per parameter, what sets it: shape, material, both, neither, undetermined."""
        return dict(self["verdict"])

    @property
    def converged(self) -> bool:
        """Whether the fit passed the convergence checks the verdict rests on."""
        return bool(self["converged"])

    @property
    def contrasts(self) -> pd.DataFrame:
        """One row per contrast (parameter, contrast, ratio and its HDI, P beyond the ROPE)."""
        return pd.DataFrame(self["contrasts"])

    @property
    def group_scales(self) -> pd.DataFrame:
        """Shape and material group scales per parameter, flattened to columns."""
        return pd.json_normalize(self["group_scales"])

    @property
    def predictions(self) -> pd.DataFrame:
        """Posterior predictive mu_s, A, b of the particle types not in the data."""
        return pd.json_normalize(
            [{k: v for k, v in r.items() if k != "speed"} for r in self["predictions"]]
        )

    def __str__(self) -> str:
        return _text(self)


def pooling_notes(result: StoredResult, where) -> list[str]:
    """Say so when mu_s was fitted without a hierarchy: contrasts are then between types."""
    if {"sigma_shape_mu_s", "mu_s_population"} & set(result.tree["posterior"].data_vars):
        return []
    return [
        f"note: {where} was fitted without a hierarchy on mu_s; contrasts are between "
        "independently fitted particle types"
    ]


def report(
    result: StoredResult | xr.DataTree,
    others: dict[str, xr.DataTree] | None = None,
    datasets=None,
    force: bool = False,
    lodo: Mapping[str, Mapping[str, Mapping]] | None = None,
    rings: Mapping | None = None,
) -> CompareReport:
    """Everything ``bayes-rheo compare`` prints: the verdict, contrasts, LOO and notes.

    A fit that has not converged (:func:`bayes_rheo.analysis.summary.convergence`) gets
    no verdict: every parameter's verdict is ``"withheld"`` and ``"converged": false``
    with the reasons. With ``force`` the verdict is computed anyway and the report is
    marked ``"unreliable": true``.

    Parameters
    ----------
    result : StoredResult or DataTree
        The hierarchical fit the verdict is read from.
    others : dict, optional
        Fits of other specs to the same data, by name, for the LOO comparison.
    datasets : sequence of Dataset, optional
        The fitted datasets; with them, each unseen type also gets its predicted
        v(r) (:func:`bayes_rheo.analysis.new_types.predict_new_type_speed`).
    force : bool
        Give the verdict of an unconverged fit, marked unreliable.
    lodo : mapping, optional
        Exact leave-one-dataset-out terms by fit name and dataset
        (:func:`bayes_rheo.batch.lodo.exact_lodo`) of the result (by its model name)
        and ``others``: the report's ``lodo`` rows (:func:`bayes_rheo.analysis.loo.exact_rows`)
        replace PSIS at the dataset level, in the table and in the rheology sentence.
    rings : mapping, optional
        Ring-level LOO by fit name (the result's model name and ``others``), moment
        matched where Pareto k is high (:func:`bayes_rheo.inference.moment_match.ring_loo`),
        in place of plain PSIS-LOO over rings.
    """
    result = StoredResult.of(result)
    dt = result.tree
    checked = convergence(dt)
    rows = contrasts(dt)
    v = verdict(dt)
    if not checked["converged"] and not force:
        v = {k: {"verdict": WITHHELD, "effects": r["effects"]} for k, r in v.items()}
    predictions = []
    for shape, material in unseen_types(dt):
        draws = predict_new_type(dt, {shape: 1.0}, material)
        row: dict[str, object] = {"shape": shape, "material": material}
        for name in draws.data_vars:
            x = draws[name].values
            lo, hi = hdi(x)
            row[name] = {"mean": float(x.mean()), "hdi_low": lo, "hdi_high": hi}
        row["speed"] = speed_summary(dt, shape, material, datasets)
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
        "lodo": None,
    }
    exponent = exponent_verdict(dt)
    if exponent is not None:  # a fit with the cooperative length's exponent free
        if not checked["converged"] and not force:
            exponent["verdict"] = WITHHELD
        out["exponent"] = exponent
    if others:
        name = dt.attrs.get("model_name", "result")
        out["loo"] = loo_comparison({name: dt, **others}, rings)
        if lodo:
            out["lodo"] = exact_rows({model: lodo[model] for model in (name, *others)})
        rheology = rheology_preference({name: dt, **others}, exact=lodo or None, rings=rings)
        if rheology is not None:
            out["rheology"] = rheology
    return CompareReport(out, notes=tuple(pooling_notes(result, result.source)))


def _exponent_lines(ev: Mapping) -> list[str]:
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


def _lodo_lines(rows: list[dict]) -> list[str]:
    """Return the lines of the exact leave-one-dataset-out table of the text report."""
    w = max(16, *(len(r["model"]) for r in rows))
    lines = [
        "exact leave-one-dataset-out over datasets (one refit per dataset, the held-out "
        "dataset's nuisances integrated; best first):",
        f"  {'model':<{w}} {'elpd':>10} {'se':>7} {'diff':>8} {'dse':>7} {'weight':>7} "
        f"{'mcse':>6} {'ess_min':>7}",
    ]
    for r in rows:
        weight = r.get("weight")
        lines.append(
            f"  {r['model']:<{w}} {r['elpd']:>10.1f} {r['se']:>7.1f} {r['elpd_diff']:>8.1f} "
            f"{r['dse']:>7.1f} {'-' if weight is None else f'{weight:.2f}':>7} "
            f"{r['mcse']:>6.2f} {r['ess_min']:>7.1f}"
        )
    low = [r["model"] for r in rows if r["ess_min"] < MIN_ESS]
    lines.append(
        "  exact: each dataset's elpd is log mean p(y | theta) over the refit's draws; mcse "
        "is its Monte Carlo error (datasets in quadrature), ess_min the fewest draws a "
        "dataset's estimate rests on"
        + (f"; below {MIN_ESS:g} for {', '.join(low)}: more draws" if low else "")
    )
    return lines


def _text(rep: Mapping) -> str:
    """Return the comparison's tables as ``bayes-rheo compare`` prints them."""
    lines = []
    if not rep["converged"]:
        lines += ["the fit has not converged:"] + [f"  {r}" for r in rep["reasons"]]
        withheld = all(w == WITHHELD for w in rep["verdict"].values())
        lines.append(
            "verdict withheld: refit with longer chains (a forced verdict is given with "
            "every line marked unreliable)"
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
            lines += [*_exponent_lines(rep["exponent"]), ""]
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
                f"{'bad k':>6}"
            )
            for r in rows:
                weight = r.get("weight", 1.0)
                lines.append(
                    f"  {r['model']:<{w}} {r['elpd']:>10.1f} {r['se']:>7.1f} "
                    f"{r.get('elpd_diff', 0.0):>8.1f} {r.get('dse', 0.0):>7.1f} "
                    f"{'-' if weight is None else f'{weight:.2f}':>7} {r['n_bad_k']:>3}/{r['n']}"
                )
            matched = sum(r.get("matched", 0) for r in rows)
            if matched:
                lines.append(
                    f"  {matched} points with Pareto k > {k_threshold_text(rows)} moment matched "
                    "(Paananen et al. 2021); bad k counts those still above it"
                )
            if not rows[0].get("reliable", True):
                bad, total = sum(r["n_bad_k"] for r in rows), sum(r["n"] for r in rows)
                lines.append(
                    f"  PSIS-LOO is unreliable here (Pareto k > {k_threshold_text(rows)} for "
                    f"{bad} of {total} points): no stacking weights"
                    + (
                        "; the exact leave-one-dataset-out below replaces it"
                        if level == "datasets" and rep.get("lodo")
                        else "; the leading fits' points are reliable, their differences "
                        "are read below"
                        if readable(rows)
                        else ", and the elpd differences are not a preference"
                    )
                )
        if rep.get("lodo"):
            lines += ["", *_lodo_lines(rep["lodo"])]
    if rep.get("rheology"):
        models = "; ".join(rep["rheology"]["models"])
        how = "exact LODO and PSIS-LOO" if rep["rheology"].get("exact") else "PSIS-LOO"
        lines += ["", f"which rheology ({how} among {models}):"]
        lines.append("  " + rep["rheology"]["sentence"])
    if rep["unreliable"] and not all(w == WITHHELD for w in rep["verdict"].values()):
        start = lines.index("verdict (" + rep["rule"] + "):")
        lines[start:] = [
            f"UNRELIABLE | {line}" if line.strip() else line for line in lines[start:]
        ]
    return "\n".join(lines)


class _Ranking(_Report):
    """Candidate runs ranked (``candidates``, best first), with the ranking's notes.

    Attributes
    ----------
    notes : tuple of str
        What the ranking assumes that the reader should know.
    """

    @property
    def table(self) -> pd.DataFrame:
        """The candidates, one row each, best first."""
        return pd.DataFrame(self["candidates"])


class DesignReport(_Ranking):
    """Candidate runs ranked by the information they would give (``bayes-rheo design``).

    The dict ``bayes-rheo design --format json`` prints: ``target`` and ``candidates``
    (one row per candidate, best first; :func:`bayes_rheo.analysis.design.design`).
    """

    def __str__(self) -> str:
        return format_design(self["candidates"], tuple(self["target"]))


def design_report(
    dt: xr.DataTree, candidates, target: tuple[str, ...], *, draws: int, seed: int
) -> DesignReport:
    """Rank ``candidates`` for ``target`` on the fit ``dt`` (:func:`design`), with its notes."""
    rows = design(dt, candidates, target=target, n_draws=draws, seed=seed)
    notes = []
    if "wall_fluidity_fraction" in dt["posterior"]:
        notes.append(
            "note: this fit weighs its walls past yield with the wall law; the design "
            "predicts a candidate's wall past yield at its local fluidity (f = 1), so a "
            "transitional wall there gives less on b than predicted"
        )
    return DesignReport({"target": list(target), "candidates": rows}, notes=tuple(notes))


class DiscriminationReport(_Ranking):
    """Candidate runs ranked by how well they would tell two rheologies apart.

    The dict ``bayes-rheo design --against RIVAL --format json`` prints: ``models``
    (this fit's model and the rival's), ``se_multiple`` (the rule's se multiple) and
    ``candidates`` (one row per candidate, best first;
    :func:`bayes_rheo.analysis.discriminate.discriminate`).
    """

    def __str__(self) -> str:
        return format_discrimination(self["candidates"], tuple(self["models"]))


def discrimination_report(
    result: StoredResult, rival: StoredResult, candidates, *, draws: int, seed: int
) -> DiscriminationReport:
    """Rank ``candidates`` by the expected elpd difference of ``result`` and ``rival``."""
    rows = discriminate(result, rival, candidates, n_draws=draws, seed=seed)
    names = [_model_name(result), _model_name(rival)]
    if names[0] == names[1]:
        names = [f"{names[0]} ({result.source})", f"{names[1]} ({rival.source})"]
    notes = []
    if result.spec.content_hash() == rival.spec.content_hash():
        notes.append(
            f"note: {rival.source} is a fit of the same model as {result.source}: the "
            "differences measure only the two posteriors' Monte Carlo error"
        )
    notes.append(
        "note: the run's basal friction, packing layer and walls are each model's draws of "
        "the reference run's, not refitted to the run: a model that could absorb the run "
        "by moving them is scored as if it could not"
    )
    return DiscriminationReport(
        {"models": names, "se_multiple": SE_MULTIPLE, "candidates": rows}, notes=tuple(notes)
    )

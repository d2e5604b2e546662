"""Simulation-based calibration of the one-particle-type model (slow, opt-in).

Run: python3 -m uv run python benchmarks/sbc.py [--reps 100] [--draws 400] [--out sbc]

Each replication draws (mu_s, A, b and every nuisance parameter) and a full set of
measurements from the model's own prior predictive, with the ring radii, standard
errors and stresses of the bundled acrylic-ellipse 10 kPa dataset as the design, fits
the model to those measurements, and records the rank of the true mu_s, A, b among
thinned posterior draws. Calibrated inference gives uniform ranks: the script prints a
chi-square uniformity test per parameter and writes rank histograms.
"""

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pymc as pm
from scipy import stats

from bayes_rheo.cli import BUNDLED_DATA
from bayes_rheo.datasets import load_datasets
from bayes_rheo.fit import fit
from bayes_rheo.model import build_model
from bayes_rheo.spec import load_spec

PARAMS = ("mu_s", "A", "b")


def replicate_dataset(template, prior, pp, i):
    """The template dataset with its measurements replaced by prior predictive draw i."""
    profiles = template.profiles.copy()
    profiles["v"] = np.exp(pp["log_v"].values[0, i])
    if "phi_r_obs" in pp:
        keep = np.isfinite(template.profiles["phi"].to_numpy())
        phi = profiles["phi"].to_numpy(copy=True)
        phi[keep] = pp["phi_r_obs"].values[0, i]
        profiles["phi"] = phi
    changes = {"profiles": profiles, "P": float(pp["P_obs"].values[0, i][0])}
    if "tau_i_obs" in pp:
        changes["tau_i"] = float(pp["tau_i_obs"].values[0, i][0])
    if "tau_o_obs" in pp:
        changes["tau_o"] = float(pp["tau_o_obs"].values[0, i][0])
    if "slow_mu_s_obs" in pp:
        changes["slow_mu_s"] = float(pp["slow_mu_s_obs"].values[0, i][0])
    return dataclasses.replace(template, **changes)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--reps", type=int, default=100)
    parser.add_argument("--draws", type=int, default=400)
    parser.add_argument("--tune", type=int, default=600)
    parser.add_argument("--thin-to", type=int, default=99)
    parser.add_argument("--out", type=Path, default=Path("sbc"))
    args = parser.parse_args()
    args.out.mkdir(exist_ok=True)
    spec = load_spec()
    template = load_datasets([BUNDLED_DATA / "acrylic-ellipse-10kPa"])[0]
    with build_model([template], spec):
        prior = pm.sample_prior_predictive(draws=args.reps, random_seed=2026)
    ranks = {p: [] for p in PARAMS}
    start = time.perf_counter()
    for i in range(args.reps):
        ds = replicate_dataset(template, prior["prior"], prior["prior_predictive"], i)
        dt = fit(
            [ds],
            spec,
            draws=args.draws,
            tune=args.tune,
            chains=2,
            seed=i,
            progressbar=False,
            posterior_predictive=False,
        )
        for p in PARAMS:
            draws = dt["posterior"][p].values.ravel()
            thinned = draws[np.linspace(0, draws.size - 1, args.thin_to).astype(int)]
            ranks[p].append(int((thinned < prior["prior"][p].values[0, i][0]).sum()))
        div = int(dt["sample_stats"]["diverging"].sum())
        print(
            f"rep {i + 1}/{args.reps}: ranks "
            + ", ".join(f"{p} {ranks[p][-1]}" for p in PARAMS)
            + f", divergences {div}, {time.perf_counter() - start:.0f} s",
            flush=True,
        )
        (args.out / "ranks.json").write_text(json.dumps(ranks))
    bins = 10
    report = {}
    for p in PARAMS:
        counts, _ = np.histogram(ranks[p], bins=bins, range=(0, args.thin_to + 1))
        chi2 = stats.chisquare(counts)
        report[p] = {"counts": counts.tolist(), "chi2": chi2.statistic, "p_value": chi2.pvalue}
        print(f"{p}: rank histogram {counts.tolist()}, chi-square p = {chi2.pvalue:.3f}")
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(10, 3), layout="constrained")
    for ax, p in zip(axes, PARAMS, strict=True):
        ax.hist(ranks[p], bins=bins, range=(0, args.thin_to + 1), color="0.6", edgecolor="k")
        ax.axhline(args.reps / bins, color="C3", ls="--")
        ax.set_title(f"{p} (chi2 p = {report[p]['p_value']:.2f})")
        ax.set_xlabel("rank of truth")
    fig.savefig(args.out / "ranks.png", dpi=120)


if __name__ == "__main__":
    main()

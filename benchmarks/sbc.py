"""Simulation-based calibration of the one-particle-type model (slow, opt-in).

Run: python3 -m uv run python benchmarks/sbc.py [--reps 100] [--draws 300] [--out sbc]

Each replication draws (mu_s, A, b and every nuisance parameter) and a full set of
measurements from the model's own prior predictive, with the ring radii, standard
errors and stresses of the bundled acrylic-ellipse 10 kPa dataset as the design, fits
the model to those measurements, and records the rank of the true mu_s, A, b among
thinned posterior draws. Calibrated inference gives uniform ranks: the script prints a
chi-square uniformity test per parameter and writes rank histograms.

The model is compiled once: the observations live in ``pm.Data`` containers and each
replication swaps them (nutpie's ``with_data``), so everything else -- the design,
the prior, the data-independent constants -- is exactly the model that generated the
replicate.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import nutpie
import pymc as pm
from scipy import stats

from bayes_rheo.cli import BUNDLED_DATA
from bayes_rheo.inference.model import build_model
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.spec import load_spec

PARAMS = ("mu_s", "A", "b")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--reps", type=int, default=100)
    parser.add_argument("--draws", type=int, default=300)
    parser.add_argument("--tune", type=int, default=400)
    parser.add_argument("--chains", type=int, default=2)
    parser.add_argument("--cores", type=int, default=2)
    parser.add_argument("--thin-to", type=int, default=99)
    parser.add_argument("--out", type=Path, default=Path("sbc"))
    args = parser.parse_args()
    args.out.mkdir(exist_ok=True)
    spec = load_spec()
    template = load_datasets([BUNDLED_DATA / "acrylic-ellipse-10kPa"])[0]
    model = build_model([template], spec)
    data_of = {rv.name: model.rvs_to_values[rv].name for rv in model.observed_RVs}
    with model:
        prior = pm.sample_prior_predictive(draws=args.reps, random_seed=2026)
    t0 = time.perf_counter()
    compiled = nutpie.compile_pymc_model(model)
    print(f"compiled once in {time.perf_counter() - t0:.1f} s", flush=True)
    log_path = args.out / "replications.jsonl"
    log_path.write_text("")
    ranks = {p: [] for p in PARAMS}
    start = time.perf_counter()
    for i in range(args.reps):
        pp = prior["prior_predictive"]
        data = {data_of[name]: pp[name].values[0, i] for name in data_of}
        t = time.perf_counter()
        dt = nutpie.sample(
            compiled.with_data(**data),
            draws=args.draws,
            tune=args.tune,
            chains=args.chains,
            cores=args.cores,
            seed=i,
            progress_bar=False,
            adaptation=spec.sampler.adaptation,
            target_accept=spec.sampler.target_accept,
        )
        row = {"rep": i, "seconds": time.perf_counter() - t}
        for p in PARAMS:
            draws = dt["posterior"][p].values.ravel()
            thinned = draws[np.linspace(0, draws.size - 1, args.thin_to).astype(int)]
            truth = float(prior["prior"][p].values[0, i][0])
            ranks[p].append(int((thinned < truth).sum()))
            row[p] = {"truth": truth, "rank": ranks[p][-1]}
        stats_ = dt["sample_stats"]
        row["divergences"] = int(stats_["diverging"].sum())
        row["mean_tree_size"] = float(stats_["n_steps"].mean())
        with log_path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        print(
            f"rep {i + 1}/{args.reps}: ranks "
            + ", ".join(f"{p} {ranks[p][-1]}" for p in PARAMS)
            + f", divergences {row['divergences']}, steps {row['mean_tree_size']:.0f}, "
            f"{row['seconds']:.0f} s (total {time.perf_counter() - start:.0f} s)",
            flush=True,
        )
    bins = 10
    report = {"reps": args.reps, "thin_to": args.thin_to, "draws": args.draws}
    for p in PARAMS:
        counts, _ = np.histogram(ranks[p], bins=bins, range=(0, args.thin_to + 1))
        chi2 = stats.chisquare(counts)
        ks = stats.kstest((np.array(ranks[p]) + 0.5) / (args.thin_to + 1), "uniform")
        report[p] = {
            "counts": counts.tolist(),
            "chi2": float(chi2.statistic),
            "chi2_p": float(chi2.pvalue),
            "ks_p": float(ks.pvalue),
        }
        print(
            f"{p}: rank histogram {counts.tolist()}, chi-square p = {chi2.pvalue:.3f}, "
            f"KS p = {ks.pvalue:.3f}"
        )
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(10, 3), layout="constrained")
    lo, hi = stats.binom.interval(0.99, args.reps, 1 / bins)
    for ax, p in zip(axes, PARAMS, strict=True):
        ax.axhspan(lo, hi, color="0.9")
        ax.hist(ranks[p], bins=bins, range=(0, args.thin_to + 1), color="0.6", edgecolor="k")
        ax.axhline(args.reps / bins, color="C3", ls="--")
        ax.set_title(f"{p} (chi-square p = {report[p]['chi2_p']:.2f})")
        ax.set_xlabel("rank of truth")
    fig.savefig(args.out / "ranks.png", dpi=120)


if __name__ == "__main__":
    main()

"""Does the design's prediction come true? Simulate two candidate runs, refit, compare sd.

Run: python3 -m uv run python benchmarks/design_check.py --result results/fit.nc
     [--candidates models/candidates.toml] [--target b] [--low LABEL] [--draw 0]
     [--draws 1000] [--tune 1000] [--seed 0]

Ranks the candidates with ``bayes-rheo design`` (and times it), then for the top-ranked
candidate and a low-ranked one (default: a repeat of the fitted run nearest the cell's
own pressure and wall speed) simulates the run from one posterior draw with the
observation noise (:func:`bayes_rheo.simulate.candidate_run`), refits the result's
datasets plus that run with the result's spec, and prints the predicted and the
realised posterior sd of log target for the candidate's type, their ratio, and the
refit's diagnostics. The check: the top candidate shrinks the target more, and its
predicted sd is within a factor 1.5 of the realised one.
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse
import tempfile
import time
from pathlib import Path

import arviz as az
import numpy as np

from bayes_rheo import simulate
from bayes_rheo.analysis.design import design, format_design
from bayes_rheo.analysis.summary import convergence
from bayes_rheo.inference.fit import fit
from bayes_rheo.io.candidates import load_candidates
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import shipped
from bayes_rheo.io.results import StoredResult, load


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--result", type=Path, default=Path("results/fit.nc"))
    parser.add_argument("--candidates", type=Path, default=shipped("models") / "candidates.toml")
    parser.add_argument("--target", default="b")
    parser.add_argument("--low", default=None, help="label of the low-ranked candidate")
    parser.add_argument("--draw", type=int, default=0, help="posterior draw the runs come from")
    parser.add_argument("--draws", type=int, default=1000)
    parser.add_argument("--tune", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    dt = load(args.result)
    cands = load_candidates(args.candidates)
    times = []
    for _ in range(3):
        t = time.perf_counter()
        rows = design(dt, cands, target=(args.target,))
        times.append(time.perf_counter() - t)
    print(format_design(rows, (args.target,)))
    print(f"design: {len(cands)} candidates x 100 draws, median {np.median(times):.1f} s of 3")
    by_label = {c.label: c for c in cands}
    top = rows[0]
    if args.low is None:
        ref = [r for r in rows if r["particle"] == top["particle"] and r["cell"] == top["cell"]]
        low = min(
            ref,
            key=lambda r: (
                abs(np.log(r["wall_speed_over_d"] / r["cell_wall_speed_over_d"]))
                + abs(np.log(r["P"] / 10000.0))
            ),
        )
    else:
        low = next(r for r in rows if r["label"] == args.low)
    spec = StoredResult(dt).spec
    post = dt["posterior"]
    for row in (top, low):
        cand = by_label[row["label"]]
        sim = simulate.candidate_run(dt, cand, draw=args.draw, seed=args.seed, name="candidate")
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            datasets = StoredResult(dt).datasets
            sim.write(tmp / "new" / "candidate")
            datasets = [*datasets, *load_datasets([tmp / "new" / "candidate"])]
            t = time.perf_counter()
            refit = fit(
                datasets, spec, draws=args.draws, tune=args.tune, seed=args.seed,
                progress="quiet", posterior_predictive=False,
            )  # fmt: skip
            wall = time.perf_counter() - t
        particle = cand.particle
        realised = float(np.log(refit["posterior"][args.target].sel(particle=particle)).std())
        now = float(np.log(post[args.target].sel(particle=particle)).std())
        predicted = row[f"sd_predicted_{args.target}"]
        at_draw = design(dt, [cand], target=(args.target,), draw_index=[args.draw])[0]
        predicted_at_draw = at_draw[f"sd_predicted_{args.target}"]
        s = az.summary(refit, var_names=[args.target], kind="diagnostics")
        status = convergence(refit)
        print(
            f"{row['label']} (rank {row['rank']}): sd of log {args.target} now {now:.3f}, "
            f"predicted {predicted:.3f} (averaged over 100 draws; {predicted_at_draw:.3f} at "
            f"the simulated draw), realised {realised:.3f}, predicted / realised "
            f"{predicted / realised:.2f} ({predicted_at_draw / realised:.2f} at the draw); refit {wall:.0f} s, R-hat max {s['r_hat'].max():.3f}, "
            f"bulk ESS min {s['ess_bulk'].min():.0f}, divergences "
            f"{int(refit['sample_stats']['diverging'].sum())}, "
            f"{'converged' if status['converged'] else 'NOT converged'}; "
            f"truth of the simulated run: {args.target} = {sim.truth[args.target]:.3g}"
        )


if __name__ == "__main__":
    main()

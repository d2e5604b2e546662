"""The eight-dataset hierarchical fit and the whole comparison, timed.

Run: python3 -m uv run python benchmarks/hierarchy.py [--draws N] [--tune N] [--specs] [--out DIR]

1. The default spec on all bundled datasets, 4 chains (default 1000 draws after 1000
   tuning): wall time including compilation, R-hat, bulk ESS of every particle
   type's mu_s, A, b, divergences, leapfrog steps per draw; then the verdict.
2. With --specs, also every comparison spec (pooled, shape, material, paper, local)
   on the same data and the LOO table, each fit timed, and the total.
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse
import time
from pathlib import Path

import arviz as az

from bayes_rheo.analysis.reports import report
from bayes_rheo.batch.refit import COMPARISON_SPECS
from bayes_rheo.inference.fit import fit
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.results import save
from bayes_rheo.io.spec import MODELS, load_spec


def timed_fit(datasets, spec, args):
    t = time.perf_counter()
    dt = fit(
        datasets,
        spec,
        draws=args.draws,
        tune=args.tune,
        chains=4,
        seed=1,
        progress="phases",
        posterior_predictive=False,
    )
    wall = time.perf_counter() - t
    ss = dt["sample_stats"]
    if args.out:
        save(dt, args.out / f"{spec.name}.nc")
    print(
        f"{spec.name}: compilation {ss.attrs['compile_time_s']:.0f} s, start (optimiser) "
        f"{ss.attrs['start_time_s']:.0f} s, log density there {ss.attrs['start_logp']:.1f}",
        flush=True,
    )
    names = [n for n in ("mu_s", "A", "b") if n in dt["posterior"]]
    s = az.summary(dt, var_names=names)
    print(
        f"{spec.name}: wall {wall:.0f} s (sampling {dt['posterior'].attrs.get('sampling_time', float('nan')):.0f} s), "
        f"R-hat max {s['r_hat'].max():.3f}, bulk ESS min {s['ess_bulk'].min():.0f}, "
        f"divergences {int(ss['diverging'].sum())}, leapfrog steps per draw "
        f"{float(ss['n_steps'].mean()):.0f}",
        flush=True,
    )
    print(s.to_string(), flush=True)
    return dt, wall


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--draws", type=int, default=1000)
    parser.add_argument("--tune", type=int, default=1000)
    parser.add_argument("--specs", action="store_true")
    parser.add_argument("--out", type=Path, help="folder to save every fit in (NAME.nc)")
    args = parser.parse_args()
    datasets = load_datasets([BUNDLED_DATA])
    dt, total = timed_fit(datasets, load_spec(), args)
    others = {}
    if args.specs:
        for name in COMPARISON_SPECS:
            others[name], wall = timed_fit(datasets, load_spec(MODELS / f"{name}.toml"), args)
            total += wall
    t = time.perf_counter()
    text = str(report(dt, others or None, datasets=datasets))
    total += time.perf_counter() - t
    print(text)
    print(f"whole comparison: {total:.0f} s wall")


if __name__ == "__main__":
    main()

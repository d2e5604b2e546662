"""Does the default fit converge whatever the seed? Fits of one simulated design, N seeds.

Run: python3 -m uv run python benchmarks/robustness.py [--spec data/mixed.toml]
     [--seeds 10] [--first-seed 0] [--draws 3000] [--tune 400] [--fixed-draws]
     [--model cooperative] [--datasets NAME ...] [--nuts KEY=VALUE ...]

Simulates the datasets of a simulation spec (default: data/mixed.toml, a cell, grain
size and pressures unlike the bundled data, each grain shape sheared once creeping
and once flowing; data/flowing.toml is the flowing 2 x 2 scenario), fits
them (a new noise realisation per seed with ``--realisations``, which also counts the
94% intervals of b that miss their truth) with the model spec once per sampler seed
(4 chains) as ``bayes-rheo fit`` does by
default (sampling until every mu_s, A, b and group scale has R-hat <= 1.01 and bulk and
tail ESS >= 400, checked every 100 draws, at most ``--draws`` per chain), and prints per
seed the wall time, the draws per chain, leapfrog steps per draw, the worst R-hat and
bulk ESS over every type's mu_s, A, b and the group scales, the divergences, and whether
the fit counts as converged: the stopping rule met and divergences under 0.1% of the
draws. Then how many converged. ``--datasets`` fits a subset of the simulated datasets;
``--nuts`` passes nutpie settings over the spec's (e.g. ``step_size_window=0.3``).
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
from bayes_rheo.analysis.compare import verdict
from bayes_rheo.analysis.summary import diagnostics, enough_draws
from bayes_rheo.inference.fit import fit
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.spec import load_spec
from bayes_rheo.problem.observation import inner_wall_regimes

DIVERGENCES_MAX = 0.001  # the robustness criterion, stricter than compare's gate


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--spec", default="data/mixed.toml")
    parser.add_argument("--model", default="cooperative")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--draws", type=int, default=3000)
    parser.add_argument("--tune", type=int, default=400, help="as `bayes-rheo fit`")
    parser.add_argument("--fixed-draws", action="store_true")
    parser.add_argument("--datasets", nargs="+")
    parser.add_argument("--nuts", nargs="+", default=[], metavar="KEY=VALUE")
    parser.add_argument(
        "--realisations", action="store_true", help="simulate the data anew for every seed"
    )
    args = parser.parse_args()
    nuts = {k: _number(v) for k, v in (item.split("=", 1) for item in args.nuts)}
    spec = load_spec(args.model)
    sim_spec = simulate.load_scenario(args.spec)
    print(
        f"{args.spec}; model {spec.name}; 4 x ({args.tune} + "
        f"{'' if args.fixed_draws else 'at most '}{args.draws})"
        + ("; a new noise realisation per seed" if args.realisations else "")
        + "".join(f"; {k} = {v:g}" for k, v in nuts.items())
    )

    def simulated(offset):
        folder = Path(tempfile.mkdtemp())
        realisation = {**sim_spec, "seed": sim_spec["seed"] + offset}
        for name, sim in simulate.simulate_all(realisation).items():
            sim.write(folder / name)
        return load_datasets(
            sorted(p for p in folder.iterdir() if not args.datasets or p.name in args.datasets)
        )

    datasets = simulated(0)
    for w in inner_wall_regimes(datasets, spec):
        print(f"  {w.dataset}: inner wall {w.regime}, {w.reason}")
    truth = {ds.particle: ds.truth for ds in datasets if ds.truth}
    converged = 0
    misses = intervals = 0
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        if args.realisations:
            datasets = simulated(seed)
        t = time.perf_counter()
        dt = fit(
            datasets, spec, draws=args.draws, tune=args.tune, chains=4, seed=seed,
            progress="quiet", posterior_predictive=False, nuts=nuts or None,
            **({} if args.fixed_draws else {"until": enough_draws, "check_every": 100}),
        )  # fmt: skip
        wall = time.perf_counter() - t
        names = [n for n in ("mu_s", "A", "b") if n in dt["posterior"]]
        s = az.summary(dt, var_names=names, ci_kind="hdi", ci_prob=0.94)
        outside = [
            f"{n}[{p}]"
            for n in names
            for p, t in truth.items()
            if not s.loc[f"{n}[{p}]", "hdi94_lb"] <= t[n] <= s.loc[f"{n}[{p}]", "hdi94_ub"]
        ]
        ss = dt["sample_stats"]
        div = np.asarray(ss["diverging"])
        rule, _ = enough_draws(dt)
        ok = rule and div.mean() < DIVERGENCES_MAX
        d = diagnostics(dt, group_scales=True)
        converged += ok
        print(
            f"seed {seed}: wall {wall:.0f} s, {div.shape[1]} draws per chain, "
            f"{float(ss['n_steps'].mean()):.0f} steps per draw, "
            f"R-hat max {d['r_hat'].max():.3f} ({d['r_hat'].idxmax()}), bulk ESS min "
            f"{d['ess_bulk'].min():.0f} ({d['ess_bulk'].idxmin()}), "
            f"divergences {int(div.sum())}: {'converged' if ok else 'NOT converged'}; "
            f"truth outside the 94% HDI: {', '.join(outside) or 'none'}; verdict "
            + (", ".join(f"{k} {v['verdict']}" for k, v in verdict(dt).items()) or "none")
        )
        misses += sum(o.startswith("b[") for o in outside)
        intervals += sum(f"b[{p}]" in s.index for p in truth)
    print(f"converged: {converged} of {args.seeds}")
    print(f"94% HDIs of b missing their truth: {misses} of {intervals}")


def _number(text: str) -> int | float:
    return int(text) if text.lstrip("-").isdigit() else float(text)


if __name__ == "__main__":
    main()

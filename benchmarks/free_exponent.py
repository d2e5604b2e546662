"""Does the free exponent converge on flowing data, and does nu's 94% HDI cover its truth?

Run: python3 -m uv run python benchmarks/free_exponent.py [--nu 0.35 0.5] [--seeds 10]
     [--first-seed 0] [--draws 3000] [--tune 400] [--results PATH] [--redo]

For each truth of the exponent (``--nu``, every particle type of data/flowing.toml given
that ``nu``) and each seed, simulates a new noise realisation of the flowing 2 x 2
scenario (the scenario's seed plus the seed), fits it with models/free_exponent.toml as
``bayes-rheo fit`` does by default (4 chains, 400 tuning draws, sampling until every
mu_s, A, b, nu and group scale has R-hat <= 1.01 and bulk and tail ESS >= 400, checked
every 100 draws, at most ``--draws`` per chain; the sampler seeded with the seed), and
prints per fit: converged (the stopping rule met and
:func:`bayes_rheo.analysis.summary.convergence` satisfied, divergences included), the
largest R-hat, the smallest bulk and tail ESS, divergences, draws per chain, leapfrog
steps per draw, wall time, and how many of the four types' nu truths fall inside their
94% HDI. Then the totals. Each fit's figures go to ``--results`` (JSON) as soon as it
ends; a rerun skips the fits found there (``--redo`` refits them).
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse
import json
import tempfile
import time
from pathlib import Path

import arviz as az
import numpy as np
from scipy.stats import binom

from bayes_rheo import simulate
from bayes_rheo.analysis.summary import CHECK_EVERY, convergence, diagnostics, enough_draws
from bayes_rheo.inference.fit import fit
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.spec import load_spec

RESULTS = Path(__file__).parent / "results" / "free_exponent.json"


def simulated(nu: float, seed: int, folder: Path):
    """The flowing scenario with exponent ``nu``, noise realisation ``seed``."""
    scenario = simulate.load_scenario(BUNDLED_DATA / "flowing.toml")
    scenario["seed"] += seed
    for particle in scenario["particle"].values():
        particle["nu"] = nu
    for name, sim in simulate.simulate_all(scenario).items():
        sim.write(folder / name)
    return load_datasets(sorted(folder.iterdir()))


def one_fit(nu: float, seed: int, draws: int, tune: int) -> dict:
    """Fit one realisation and return its figures."""
    with tempfile.TemporaryDirectory() as tmp:
        datasets = simulated(nu, seed, Path(tmp))
        t = time.perf_counter()
        dt = fit(
            datasets, load_spec("free_exponent"), draws=draws, tune=tune, chains=4, seed=seed,
            progress="quiet", posterior_predictive=False, until=enough_draws,
            check_every=CHECK_EVERY,
        )  # fmt: skip
        wall = time.perf_counter() - t
    d = diagnostics(dt, group_scales=True)
    rule, _ = enough_draws(dt)
    verdict = convergence(dt)
    ss = dt["sample_stats"]
    s = az.summary(dt, var_names=["nu"], ci_kind="hdi", ci_prob=0.94)
    hdi = {
        str(p): [float(s.loc[f"nu[{p}]", "hdi94_lb"]), float(s.loc[f"nu[{p}]", "hdi94_ub"])]
        for p in dt["posterior"]["particle"].to_numpy()
    }
    return {
        "nu": nu,
        "seed": seed,
        "converged": bool(rule and verdict["converged"]),
        "reasons": verdict["reasons"],
        "r_hat_max": float(d["r_hat"].max()),
        "r_hat_worst": str(d["r_hat"].idxmax()),
        "ess_bulk_min": float(d["ess_bulk"].min()),
        "ess_tail_min": float(d["ess_tail"].min()),
        "divergences": int(np.asarray(ss["diverging"]).sum()),
        "draws_per_chain": int(ss.sizes["draw"]),
        "steps_per_draw": float(ss["n_steps"].mean()),
        "wall_s": wall,
        "compile_s": float(ss.attrs["compile_time_s"]),
        "start_grad_max": float(ss.attrs["start_grad_max"]),
        "nu_hdi94": hdi,
        "nu_covered": int(sum(lo <= nu <= hi for lo, hi in hdi.values())),
    }


def line(r: dict) -> str:
    return (
        f"nu {r['nu']:.2f} seed {r['seed']}: {'converged' if r['converged'] else 'NOT converged'}"
        f", R-hat max {r['r_hat_max']:.3f} ({r['r_hat_worst']}), ESS min bulk "
        f"{r['ess_bulk_min']:.0f} tail {r['ess_tail_min']:.0f}, divergences "
        f"{r['divergences']}, {r['draws_per_chain']} draws per chain, "
        f"{r['steps_per_draw']:.0f} steps per draw, wall {r['wall_s']:.0f} s; nu truth in "
        f"its 94% HDI for {r['nu_covered']} of {len(r['nu_hdi94'])} types"
    )


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--nu", type=float, nargs="+", default=[0.35, 0.5])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--draws", type=int, default=3000, help="as `bayes-rheo fit`")
    parser.add_argument("--tune", type=int, default=400, help="as `bayes-rheo fit`")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--redo", action="store_true", help="refit the fits in --results")
    args = parser.parse_args()
    done = json.loads(args.results.read_text()) if args.results.exists() else {}
    for nu in args.nu:
        rows = []
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            key = f"nu={nu:g}/seed={seed}"
            if key not in done or args.redo:
                done[key] = one_fit(nu, seed, args.draws, args.tune)
                args.results.parent.mkdir(parents=True, exist_ok=True)
                args.results.write_text(json.dumps(done, indent=1, sort_keys=True) + "\n")
            rows.append(done[key])
            print(line(done[key]), flush=True)
        n, covered = len(rows), sum(r["nu_covered"] for r in rows)
        intervals = sum(len(r["nu_hdi94"]) for r in rows)
        lo, hi = binom.interval(0.95, intervals, 0.94) if intervals else (0, 0)
        print(
            f"nu {nu:.2f}: converged {sum(r['converged'] for r in rows)} of {n}; nu truth in "
            f"its 94% HDI {covered} of {intervals} (binomial 95% range {lo:.0f}-{hi:.0f}); "
            f"wall {np.median([r['wall_s'] for r in rows]):.0f} s median, "
            f"{np.median([r['steps_per_draw'] for r in rows]):.0f} steps per draw median"
        )


if __name__ == "__main__":
    main()

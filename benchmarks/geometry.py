"""What each geometry lever buys, on the three reference posteriors.

Run: python3 -m uv run python benchmarks/geometry.py [--levers sampled integrated]
     [--posteriors bundled flowing mixed creeping] [--draws 1000] [--tune 1000] [--until]
     [--seed N]

The reference posteriors: the eight bundled datasets (sampler seed 1), the flowing
2 x 2 scenario of ``data/flowing.toml`` (seed 3), the creeping-and-flowing design of
``data/mixed.toml`` (seed 2) and the creeping hierarchy of ``data/creeping.toml`` (seed 4), each fitted with the default spec changed by one lever,
4 chains x (tune + draws), fixed draws. Per fit: leapfrog steps per draw after warm-up,
bulk ESS per 1000 gradient evaluations (warm-up included; the minimum over every
type's mu_s, A, b), wall time, the worst R-hat over mu_s, A, b and the group scales,
the smallest tail ESS, divergences. Levers: ``sampled``, half-normal group scales in the
sampler with mu_s and A centred (the model until 2026-12-17); ``integrated``, the group
variances integrated out (the default spec); ``acceptX``, integrated at target_accept X;
``depthN``, trees of at most 2^N - 1 leapfrog steps (nutpie's default N = 10); ``A+B``,
levers A and B together (``depth7+accept0.95``); ``tuneN``,
the default spec with N tuning draws per chain. With ``--until`` each fit runs as
``bayes-rheo fit`` does by default (until every mu_s, A, b and group scale has R-hat <= 1.01
and bulk and tail ESS >= 400, checked every 100 draws; ``--draws`` is then the cap), and the
table adds the draws per chain at the stop and the gradients spent in the warm-up.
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
from bayes_rheo.analysis.summary import enough_draws
from bayes_rheo.inference.fit import fit
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import shipped
from bayes_rheo.io.spec import load_spec

SEEDS = {"bundled": 1, "flowing": 3, "mixed": 2, "creeping": 4}
SIMULATED = {
    "flowing": "data/flowing.toml",
    "mixed": "data/mixed.toml",
    "creeping": "data/creeping.toml",
}


def lever(spec, name):
    """The default spec with one lever set (``A+B``: both, in that order)."""
    if "+" in name:
        for part in name.split("+"):
            spec = lever(spec, part)
        return spec
    if name == "integrated":
        return spec.model_copy(
            update={"hierarchy": spec.hierarchy.model_copy(update={"scales": "integrated"})}
        )
    if name == "sampled":
        hierarchy = spec.hierarchy.model_copy(
            update={"scales": "sampled", "centred": ["mu_s", "A"]}
        )
        return spec.model_copy(update={"hierarchy": hierarchy})
    if name.startswith("depth"):  # integrated scales, trees of at most 2^N - 1 steps
        sampler = spec.sampler.model_copy(update={"maxdepth": int(name[5:])})
        return lever(spec, "integrated").model_copy(update={"sampler": sampler})
    if name.startswith("tune"):  # the default spec; the tuning length is set by tune_of
        return lever(spec, "integrated")
    if name.startswith("accept"):  # integrated scales at another target_accept
        sampler = spec.sampler.model_copy(update={"target_accept": float(name[6:])})
        return lever(spec, "integrated").model_copy(update={"sampler": sampler})
    raise SystemExit(f"unknown lever {name!r}")


def tune_of(name, tune):
    """Tuning draws per chain for a lever (``tuneN``: N; otherwise ``tune``)."""
    return int(name[4:]) if name.startswith("tune") else tune


def posterior_data(name, folder):
    if name == "bundled":
        return load_datasets([shipped("data")])
    out = folder / name
    for ds_name, sim in simulate.simulate_all(simulate.load_scenario(SIMULATED[name])).items():
        sim.write(out / ds_name)
    return load_datasets(sorted(out.iterdir()))


def measure(datasets, spec, seed, draws, tune, until=False):
    t = time.perf_counter()
    dt = fit(
        datasets, spec, draws=draws, tune=tune, chains=4, seed=seed, progress="quiet",
        posterior_predictive=False, save_warmup=True,
        **({"until": enough_draws, "check_every": 100} if until else {}),
    )  # fmt: skip
    return statistics(dt, time.perf_counter() - t)


def statistics(dt, wall):
    """The table's figures of one fit (saved with its warm-up), ``wall`` its seconds."""
    post, ss = dt["posterior"], dt["sample_stats"]
    warm = float(dt["warmup_sample_stats"]["n_steps"].sum())
    gradients = float(ss["n_steps"].sum()) + warm
    names = [n for n in ("mu_s", "A", "b") if n in post]
    scales = sorted(str(v) for v in post.data_vars if str(v).startswith("sigma_"))
    s = az.summary(dt, var_names=names + scales, kind="diagnostics")
    rheo = s.loc[[i for i in s.index if not i.startswith("sigma_")]]
    return {
        "steps": float(ss["n_steps"].mean()),
        "ess_per_1000": 1000 * float(rheo["ess_bulk"].min()) / gradients,
        "ess_bulk": float(rheo["ess_bulk"].min()),
        "ess_tail": float(s["ess_tail"].min()),
        "worst": str(rheo["ess_bulk"].idxmin()),
        "rhat": float(s["r_hat"].max()),
        "rhat_of": str(s["r_hat"].idxmax()),
        "divergences": int(np.asarray(ss["diverging"]).sum()),
        "wall": wall,
        "sampling": float(post.attrs.get("sampling_time", np.nan)),
        "draws": int(post.sizes["draw"]),
        "warm_share": warm / gradients,
    }


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--levers", nargs="+", default=["sampled", "integrated"])
    parser.add_argument("--posteriors", nargs="+", default=list(SEEDS))
    parser.add_argument("--draws", type=int, default=1000)
    parser.add_argument("--tune", type=int, default=1000)
    parser.add_argument("--until", action="store_true", help="sample as `bayes-rheo fit` does")
    parser.add_argument(
        "--seed", type=int, help="sampler seed of every posterior (default: its own)"
    )
    args = parser.parse_args()
    base = load_spec()
    folder = Path(tempfile.mkdtemp())

    def seed_of(name):
        return SEEDS[name] if args.seed is None else args.seed

    print(
        "| posterior | lever | steps per draw | bulk ESS per 1000 gradients | wall [s] "
        "(sampling) | R-hat max | bulk ESS min (rheology) | tail ESS min | divergences | "
        "draws per chain | warm-up share of gradients |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in args.posteriors:
        datasets = posterior_data(name, folder)
        for which in args.levers:
            m = measure(
                datasets, lever(base, which), seed_of(name), args.draws,
                tune_of(which, args.tune), args.until,
            )  # fmt: skip
            print(
                f"| {name} (seed {seed_of(name)}) | {which} | {m['steps']:.0f} | "
                f"{m['ess_per_1000']:.2f} | {m['wall']:.0f} ({m['sampling']:.0f}) | "
                f"{m['rhat']:.3f} ({m['rhat_of']}) | {m['ess_bulk']:.0f} ({m['worst']}) | "
                f"{m['ess_tail']:.0f} | {m['divergences']} | {m['draws']} | "
                f"{m['warm_share']:.2f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()

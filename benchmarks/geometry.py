"""What each geometry lever buys, on the three reference posteriors.

Run: python3 -m uv run python benchmarks/geometry.py [--levers sampled integrated]
     [--posteriors bundled flowing mixed] [--draws 1000] [--tune 1000]

The reference posteriors: the eight bundled datasets (sampler seed 1), the flowing
2 x 2 scenario of ``data/flowing.toml`` (seed 3) and the creeping-and-flowing design of
``data/mixed.toml`` (seed 2), each fitted with the default spec changed by one lever,
4 chains x (tune + draws), fixed draws. Per fit: leapfrog steps per draw after warm-up,
bulk ESS per 1000 gradient evaluations (warm-up included; the minimum over every
type's mu_s, A, b), wall time, the worst R-hat over mu_s, A, b and the group scales,
the smallest tail ESS, divergences. Levers: ``sampled``, half-normal group scales in the
sampler with mu_s and A centred (the model until 2026-12-17); ``integrated``, the group
variances integrated out (the default spec); ``acceptX``, integrated at target_accept X.
"""

import argparse
import tempfile
import time
from pathlib import Path

import arviz as az
import numpy as np

from bayes_rheo import simulate
from bayes_rheo.inference.fit import fit
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import shipped
from bayes_rheo.io.spec import load_spec

SEEDS = {"bundled": 1, "flowing": 3, "mixed": 2}
SIMULATED = {"flowing": "data/flowing.toml", "mixed": "data/mixed.toml"}


def lever(spec, name):
    """The default spec with one lever set."""
    if name == "integrated":
        return spec.model_copy(
            update={"hierarchy": spec.hierarchy.model_copy(update={"scales": "integrated"})}
        )
    if name == "sampled":
        hierarchy = spec.hierarchy.model_copy(
            update={"scales": "sampled", "centred": ["mu_s", "A"]}
        )
        return spec.model_copy(update={"hierarchy": hierarchy})
    if name.startswith("accept"):  # integrated scales at another target_accept
        sampler = spec.sampler.model_copy(update={"target_accept": float(name[6:])})
        return lever(spec, "integrated").model_copy(update={"sampler": sampler})
    raise SystemExit(f"unknown lever {name!r}")


def posterior_data(name, folder):
    if name == "bundled":
        return load_datasets([shipped("data")])
    out = folder / name
    for ds_name, sim in simulate.simulate_all(simulate.load_spec(SIMULATED[name])).items():
        simulate.write_dataset(out / ds_name, sim)
    return load_datasets(sorted(out.iterdir()))


def measure(datasets, spec, seed, draws, tune):
    t = time.perf_counter()
    dt = fit(
        datasets, spec, draws=draws, tune=tune, chains=4, seed=seed, progress="quiet",
        posterior_predictive=False, save_warmup=True,
    )  # fmt: skip
    wall = time.perf_counter() - t
    post, ss = dt["posterior"], dt["sample_stats"]
    gradients = float(ss["n_steps"].sum() + dt["warmup_sample_stats"]["n_steps"].sum())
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
        "sampling": float(post.attrs["sampling_time"]),
    }


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--levers", nargs="+", default=["sampled", "integrated"])
    parser.add_argument("--posteriors", nargs="+", default=list(SEEDS))
    parser.add_argument("--draws", type=int, default=1000)
    parser.add_argument("--tune", type=int, default=1000)
    args = parser.parse_args()
    base = load_spec()
    folder = Path(tempfile.mkdtemp())
    print(
        "| posterior | lever | steps per draw | bulk ESS per 1000 gradients | wall [s] "
        "(sampling) | R-hat max | bulk ESS min (rheology) | tail ESS min | divergences |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.posteriors:
        datasets = posterior_data(name, folder)
        for which in args.levers:
            m = measure(datasets, lever(base, which), SEEDS[name], args.draws, args.tune)
            print(
                f"| {name} (seed {SEEDS[name]}) | {which} | {m['steps']:.0f} | "
                f"{m['ess_per_1000']:.2f} | {m['wall']:.0f} ({m['sampling']:.0f}) | "
                f"{m['rhat']:.3f} ({m['rhat_of']}) | {m['ess_bulk']:.0f} ({m['worst']}) | "
                f"{m['ess_tail']:.0f} | {m['divergences']} |",
                flush=True,
            )


if __name__ == "__main__":
    main()

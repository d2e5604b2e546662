"""Moment-matched leave-one-ring-out elpd against exact refits, at the rings PSIS misses.

For each case (a generator of ``benchmarks/model_recovery.py``'s flowing design at one
seed, and a fitted spec) the data are simulated and fitted at the fit's defaults; every
ring with Pareto k > 0.7 is moment matched
(:func:`bayes_rheo.inference.moment_match.ring_loo`) and then left out exactly: its row
removed from the dataset's ``profiles.csv`` (its packing fraction with it), the spec
refitted at ``--seeds`` seeds, and ``elpd_i = log mean_s p(y_i | theta_s)`` over the
refit's draws, ``p(y_i | theta)`` from the full data's own likelihood expressions.
Prints, per ring, k before and after matching, PSIS's elpd, the matched one and the
exact ones.

Run: python3 -m uv run python benchmarks/moment_match.py [--seeds 2]
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import arviz as az
import numpy as np
from model_recovery import TYPES, scenario
from scipy.special import logsumexp

from bayes_rheo import api
from bayes_rheo.analysis.loo import PARETO_K_MAX
from bayes_rheo.analysis.summary import enough_draws
from bayes_rheo.inference.fit import observation_groups
from bayes_rheo.inference.moment_match import ring_loo
from bayes_rheo.problem import resolve
from bayes_rheo.simulate import simulate_all

#: (generator, fitted spec): the cooperative model's data, fitted with its exponent free
#: and by the local law (misspecified), and data with nu = 0.35 fitted with nu free.
CASES = [("cooperative", "free_exponent"), ("cooperative", "local"), ("nu=0.35", "free_exponent")]


def fit(folders, spec, seed):
    return api.fit(api.load_datasets(folders), spec, seed=seed, progress="quiet",
                   posterior_predictive=False).tree  # fmt: skip


def exact(folders, spec, label, problem, seed, out):
    """Refit without ring ``label`` ("dataset/i"), and its elpd under the refit."""
    name, i = label.split("/")
    shutil.rmtree(out, ignore_errors=True)
    kept = []
    for folder in folders:
        shutil.copytree(folder, out / folder.name)
        if folder.name == name:
            csv = out / folder.name / "profiles.csv"
            lines = csv.read_text().splitlines(True)
            del lines[1 + int(i)]  # the header, then one row per ring
            csv.write_text("".join(lines))
        kept.append(out / folder.name)
    tree = fit(kept, spec, seed)
    loglik, _ = observation_groups(tree["posterior"].to_dataset(), problem)
    ll = loglik["log_v"].sel(ring=label).to_numpy().ravel()
    return float(logsumexp(ll) - np.log(ll.size)), enough_draws(tree)[0]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=2, help="exact refits per ring")
    args = parser.parse_args(argv)
    print("case | ring | k before -> after | PSIS | matched | exact (converged) | seconds")
    with tempfile.TemporaryDirectory() as tmp:
        for generator, spec in CASES:
            data = Path(tmp) / generator
            folders = []
            for name, sim in simulate_all(
                scenario("flowing", generator, 0, TYPES["flowing"])
            ).items():
                if not (data / name).exists():
                    sim.write(data / name)
                folders.append(data / name)
            tree = fit(folders, spec, 0)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                plain = az.loo(tree, var_name="log_v", pointwise=True)
            t0 = time.perf_counter()
            matched = ring_loo(tree, PARETO_K_MAX)
            seconds = time.perf_counter() - t0
            labels = [str(x) for x in tree["log_likelihood"]["log_v"].coords["ring"].values]
            k = np.asarray(plain.pareto_k)
            problem = resolve(api.load_datasets(folders), api.load_spec(spec))
            for j in np.flatnonzero(k > PARETO_K_MAX):
                refits = [
                    exact(folders, spec, labels[j], problem, seed, Path(tmp) / f"drop-{seed}")
                    for seed in range(1, args.seeds + 1)
                ]
                cells = ", ".join(f"{e:.3f} ({'yes' if ok else 'no'})" for e, ok in refits)
                print(
                    f"{spec} on {generator} | {labels[j]} | {k[j]:.2f} -> "
                    f"{float(np.asarray(matched.pareto_k)[j]):.2f} | "
                    f"{float(np.ravel(plain.elpd_i)[j]):.3f} | "
                    f"{float(np.ravel(matched.elpd_i)[j]):.3f} | {cells} | {seconds:.1f}",
                    flush=True,
                )


if __name__ == "__main__":
    main()

"""Exact leave-one-dataset-out against PSIS-LOO where PSIS is reliable (BENCHMARKS.md).

A case where each dataset carries little weight: eight replicate runs of one particle
type at one pressure in a 10 d gap (every fifth ring, speeds only, 30% noise: no wall
torques, no packing profile, no slow run), simulated from the cooperative model, fitted
with the unpooled spec whose dataset-level priors are tight about the truth
(:func:`write_spec`), so that a dataset adds its share of the evidence on mu_s, A, b and
little else. PSIS-LOO leaves out one whole dataset at a time
(:func:`bayes_rheo.analysis.loo.dataset_log_likelihood`), with its Pareto k; exact LODO
refits without each dataset and predicts it (:func:`bayes_rheo.batch.lodo.exact_lodo`).
Prints, per dataset and in total, elpd by both with their se, the Monte Carlo error
and effective draws of the exact estimate, and the wall time.

Run: ``nice -n 5 python3 -m uv run python benchmarks/lodo.py [--out DIR] [--psis-only]``
(``--out`` keeps the fits and the task records: a rerun resumes).
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import xarray as xr

from bayes_rheo.simulate import load_scenario, simulate_all

ROOT = Path(__file__).resolve().parent.parent
#: Replicate runs at one pressure [Pa]: the same truth, so one tight prior fits every
#: dataset's nuisances.
RUNS = 8
P_RUN = 8000.0
#: Every how many rings of the simulation a dataset keeps (few rings, little per dataset).
EVERY = 5
#: The inner wall's speed [m/s].
SCENARIO_U = 0.011
SETTINGS = dict(draws=400, tune=300, chains=2, seed=3)


def scenario() -> dict:
    """The bundled simulation's assumptions in a narrow cell, runs of acrylic circles."""
    spec = copy.deepcopy(load_scenario(ROOT / "data" / "simulation.toml"))
    spec["seed"] = 20261225
    spec["cell"] = {"R_i": 0.10, "R_o": 0.19, "wall_speed": SCENARIO_U}
    spec["common"]["v_rel_se"] = 0.3
    spec["common"]["tau0_over_P"] = 0.0
    spec["particle"] = {"acrylic-circle": spec["particle"]["acrylic-circle"]}
    spec["dataset"] = [
        {"name": f"run-{k + 1}", "particle": "acrylic-circle", "P": P_RUN,
         "P_se": 0.01 * P_RUN, "S0_paper": 0.0}
        for k in range(RUNS)
    ]  # fmt: skip
    return spec


def write_datasets(out: Path) -> tuple[list[Path], dict]:
    """Simulate the runs into ``out``: speeds only, no torques, no packing, no slow run.

    Returns the folders and the (shared) truth.
    """
    paths, truth = [], {}
    for name, sim in simulate_all(scenario()).items():
        meta = copy.deepcopy(sim.meta)
        meta["stress"] = {k: meta["stress"][k] for k in ("P", "P_se")}
        meta.pop("slow_run", None)
        profiles = sim.profiles.iloc[::EVERY].reset_index(drop=True)[["r", "v", "v_se"]]
        type(sim)(meta, profiles, sim.truth).write(out / name)
        paths.append(out / name)
        truth = sim.truth
    return paths, truth


def write_spec(out: Path, truth: dict) -> Path:
    """The unpooled spec with every dataset-level prior tight about the simulation's truth.

    Each dataset's nuisances are then (nearly) known, and what a dataset adds is its
    share of the evidence on mu_s, A, b: a case PSIS can leave out. The creeping flow's
    speeds are so sensitive to the wall stress ratio and fluidity that a 1% prior on
    them still leaves each dataset pinning its own (Pareto k 0.6-1.6 with five runs):
    they are known to 0.1% here.
    """
    ratio = truth["S0"] / (truth["mu_s"] * truth["P"])
    g_i = truth["g_i"] * truth["d"] / SCENARIO_U
    why = 'why = "known in the benchmark (tight about the truth)"'
    text = f"""base = "{ROOT / "models" / "unpooled.toml"}"
name = "unpooled-known-nuisances"

[likelihood]
extra_log_sd = 0.01
floor_log_sd = 0.05

[priors.wall_ratio]
median = {ratio!r}
sigma = 0.001
{why}

[priors.P]
sigma = 0.001
{why}

[priors.tau0_over_P]
scale = 0.001
{why}

[priors.g_i_d_over_U]
median = {g_i!r}
sigma = 0.001
{why}

[priors.g_o_d_over_U]
median = {g_i * 1e-4!r}
sigma = 0.001
{why}
"""
    path = out / "spec.toml"
    path.write_text(text)
    return path


def psis_by_dataset(dt: xr.DataTree) -> dict[str, dict]:
    """PSIS-LOO of each dataset left out whole: elpd_i and Pareto k."""
    import arviz as az

    from bayes_rheo.analysis.loo import dataset_log_likelihood

    ll = dataset_log_likelihood(dt)
    tree = xr.DataTree.from_dict(
        {
            "posterior": dt["posterior"].to_dataset(),
            "log_likelihood": xr.Dataset({"dataset_log_lik": ll}),
        }
    )
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Estimated shape parameter of Pareto")
        res = az.loo(tree, var_name="dataset_log_lik", pointwise=True)
    names = [str(x) for x in ll.coords["dataset"].values]
    elpd, k = np.ravel(res.elpd_i), np.ravel(res.pareto_k)
    return {n: {"elpd": float(e), "k": float(kk)} for n, e, kk in zip(names, elpd, k, strict=True)}


def main() -> None:
    """Fit, PSIS, exact LODO; print the table."""
    from bayes_rheo.batch.lodo import exact_lodo
    from bayes_rheo.inference.fit import fit
    from bayes_rheo.io.datasets import load_datasets
    from bayes_rheo.io.results import is_fit_of, load_result, save
    from bayes_rheo.io.spec import load_spec

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="folder kept for reruns")
    parser.add_argument("--psis-only", action="store_true", help="fit and PSIS only")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="lodo-"))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    folders, truth = write_datasets(out / "data")
    datasets = load_datasets(folders)
    spec = load_spec(write_spec(out, truth))
    path = out / "fit.nc"
    result = load_result(path) if path.exists() else None
    if result is None or not is_fit_of(result.tree, datasets, spec):
        save(fit(datasets, spec, progress="phases", posterior_predictive=False, **SETTINGS), path)
        result = load_result(path)
    t_fit = time.perf_counter() - t0
    psis = psis_by_dataset(result.tree)
    rings = {ds.name: int(((ds.r > ds.R_i) & (ds.r < ds.R_o)).sum()) for ds in datasets}
    print(f"{len(datasets)} datasets ({', '.join(f'{n}: {r} rings' for n, r in rings.items())})")
    print(f"full fit ({spec.name}, {SETTINGS}): {t_fit:.0f} s")
    if args.psis_only:
        for name, row in psis.items():
            print(f"  {name:<14} elpd_psis {row['elpd']:9.2f}  k {row['k']:.2f}")
        return
    t1 = time.perf_counter()
    terms = exact_lodo(
        path, result, {spec.name: result.tree}, workers=args.workers,
        **SETTINGS,
    )[spec.name]  # fmt: skip
    t_lodo = time.perf_counter() - t1
    n = len(psis)
    e_psis = np.array([psis[d]["elpd"] for d in psis])
    e_exact = np.array([terms[d]["elpd"] for d in psis])
    print(
        f"{'dataset':<14} {'elpd_psis':>10} {'k':>5} {'elpd_exact':>11} {'mcse':>6} "
        f"{'ess':>6} {'inner_ess_min':>13} {'particles':>10} {'diff':>7}"
    )
    for name in psis:
        t = terms[name]
        print(
            f"{name:<14} {psis[name]['elpd']:>10.2f} {psis[name]['k']:>5.2f} "
            f"{t['elpd']:>11.2f} {t['mcse']:>6.2f} {t['ess']:>6.1f} {t['inner_ess_min']:>13.1f} "
            f"{t['particles']:>10} {t['elpd'] - psis[name]['elpd']:>7.2f}"
        )
    diff = e_exact - e_psis
    se_psis = float(np.sqrt(n * np.var(e_psis)))
    se_exact = float(np.sqrt(n * np.var(e_exact)))
    se_diff = float(np.sqrt(n * np.var(diff)))
    mcse = float(np.sqrt(sum(terms[d]["mcse"] ** 2 for d in psis)))
    print(
        f"total: elpd_psis {e_psis.sum():.2f} (se {se_psis:.2f}), elpd_exact {e_exact.sum():.2f} "
        f"(se {se_exact:.2f}, Monte Carlo error {mcse:.2f}); exact - psis {diff.sum():.2f} "
        f"(se of the paired difference {se_diff:.2f}); max Pareto k {max(r['k'] for r in psis.values()):.2f}"
    )
    within = abs(diff.sum()) <= 2 * max(se_psis, 1e-12)
    print(f"exact within 2 se of PSIS: {within} (|{diff.sum():.2f}| vs 2 x {se_psis:.2f})")
    print(f"wall time: fit {t_fit:.0f} s, exact LODO {t_lodo:.0f} s ({n} refits, 2 workers)")


if __name__ == "__main__":
    main()

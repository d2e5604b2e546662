"""Inner walls past yield: b and each wall's P(local) over realisations of a scenario.

Run: python3 -m uv run python benchmarks/walls.py --out DIR
     [--scenario data/transitional.toml] [--realisations 10]
     [--models cooperative wall_law] [--datasets NAME ...] [--workers 2]

Each realisation is the scenario simulated with its seed moved by the realisation's
index (realisation 0 is the scenario as written), then fitted at the defaults (4 chains,
400 tuning draws, draws until converged, at most 3000) with every model of ``--models``,
as tasks on the batch layer (Dask, ``--workers`` single-threaded processes; resumable:
rerun the command to finish). ``--datasets`` fits only the named datasets of each
realisation. Printed per model and particle type: how often b's truth lies inside its
94% HDI, the mean of |posterior mean - truth| / posterior sd, the median posterior sd of
b, each wall's mean P(local) against its truth (local when the scenario's
``wall_local_fraction`` is 1), and the worst convergence figures (R-hat and bulk ESS
over mu_s, A, b and the group scales, divergences, leapfrog steps per draw).
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

from bayes_rheo.batch.core import Task, read_record, run  # noqa: E402

FUNC = "walls:fit_realisation"


def fit_realisation(scenario: str, index: int, model: str, datasets: list[str]) -> dict:
    """Simulate realisation ``index`` of ``scenario`` and fit it with ``model`` (worker side)."""
    import time

    import arviz as az

    from bayes_rheo import simulate
    from bayes_rheo.analysis.summary import CHECK_EVERY, convergence, diagnostics, enough_draws
    from bayes_rheo.inference.fit import fit
    from bayes_rheo.io.datasets import load_datasets
    from bayes_rheo.io.spec import load_spec

    scene = simulate.load_scenario(Path(scenario))
    scene["seed"] = int(scene["seed"]) + 7919 * index
    fraction = {e["name"]: e.get("wall_local_fraction") for e in scene["dataset"]}
    sims = simulate.simulate_all(scene)
    spec = load_spec(model)
    with tempfile.TemporaryDirectory() as tmp:
        names = [n for n in sims if not datasets or n in datasets]
        for name in names:
            sims[name].write(Path(tmp) / name)
        data = load_datasets([Path(tmp) / n for n in names])
        start = time.perf_counter()
        dt = fit(
            data, spec, draws=3000, seed=index, progress="quiet", posterior_predictive=False,
            nuts={"cores": 1}, until=enough_draws, check_every=CHECK_EVERY,
        )  # fmt: skip
        seconds = time.perf_counter() - start
    post = dt["posterior"]
    out = {"seconds": seconds, "types": {}, "walls": {}}
    for p in post.coords["particle"].values:
        truth = float(scene["particle"][str(p)]["b"])
        b = post["b"].sel(particle=p)
        lo, hi = (float(x) for x in az.hdi(b.values.reshape(1, -1).T.ravel(), prob=0.94))
        out["types"][str(p)] = {
            "truth": truth, "mean": float(b.mean()), "sd": float(b.std()),
            "hdi": [lo, hi], "covered": bool(lo <= truth <= hi),
        }  # fmt: skip
    if "wall_local_probability" in post:
        p_local = post["wall_local_probability"].mean(("chain", "draw"))
        (dim,) = p_local.dims
        for name in p_local.coords[dim].values:
            f = fraction.get(str(name))
            out["walls"][str(name)] = {
                "p_local": float(p_local.sel({dim: name})),
                "fraction": 1.0 if f is None else float(f),
            }
    table = diagnostics(dt, group_scales=True)
    ss = dt["sample_stats"]
    out |= {
        "converged": bool(convergence(dt)["converged"]),
        "r_hat": float(table["r_hat"].max()),
        "ess_bulk": float(table["ess_bulk"].min()),
        "divergences": int(ss["diverging"].sum()),
        "draws": int(post.sizes["draw"]),
        "steps_per_draw": float(ss["n_steps"].mean()),
    }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default=str(ROOT / "data" / "transitional.toml"))
    ap.add_argument("--realisations", type=int, default=10)
    ap.add_argument("--only", type=int, nargs="*", help="these realisations of them only")
    ap.add_argument("--models", nargs="+", default=["cooperative", "wall_law"])
    ap.add_argument("--datasets", nargs="*", default=[])
    ap.add_argument("--out", required=True)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(HERE))
    os.environ["PYTHONPATH"] = os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])
    tasks = [
        Task(
            key=f"{Path(model).stem}-{i}",
            func=FUNC,
            kwargs={
                "scenario": str(Path(args.scenario).resolve()),
                "index": i,
                "model": model,
                "datasets": list(args.datasets),
            },
        )  # fmt: skip
        for i in range(args.realisations)
        for model in args.models
        if not args.only or i in args.only
    ]
    run(tasks, args.out, workers=args.workers, progress=print)
    for model in args.models:
        indices = [i for i in range(args.realisations) if not args.only or i in args.only]
        records = [read_record(Path(args.out), f"{Path(model).stem}-{i}") for i in indices]
        done = [r["result"] for r in records if r and r.get("status") == "done"]
        print(f"\n{model}: {len(done)} of {len(indices)} realisations")
        if not done:
            continue
        for p in done[0]["types"]:
            rows = [r["types"][p] for r in done]
            z = [abs(r["mean"] - r["truth"]) / r["sd"] for r in rows]
            print(
                f"  b[{p}] truth {rows[0]['truth']}: inside the 94% HDI in "
                f"{sum(r['covered'] for r in rows)} of {len(rows)}; mean |mean - truth| / sd "
                f"{np.mean(z):.2f}; median sd {np.median([r['sd'] for r in rows]):.3g}; means "
                + ", ".join(f"{r['mean']:.2f}" for r in rows)
            )
        walls = sorted({w for r in done for w in r["walls"]})
        for w in walls:
            ps = [r["walls"][w]["p_local"] for r in done if w in r["walls"]]
            f = done[0]["walls"][w]["fraction"]
            print(f"  {w} (f = {f:g}): P(local) mean {np.mean(ps):.2f}, each "
                  + ", ".join(f"{x:.2f}" for x in ps))  # fmt: skip
        print(
            f"  converged {sum(r['converged'] for r in done)} of {len(done)}; worst R-hat "
            f"{max(r['r_hat'] or 0 for r in done):.3f}; min bulk ESS "
            f"{min(r['ess_bulk'] or 0 for r in done):.0f}; divergences "
            f"{sum(r['divergences'] for r in done)} in "
            f"{sum(4 * r['draws'] for r in done)} draws; steps per draw median "
            f"{np.median([r['steps_per_draw'] for r in done]):.0f}; fit time median "
            f"{np.median([r['seconds'] for r in done]):.0f} s"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

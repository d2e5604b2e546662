"""Does the design predict the run a lab will get? Predicted against realised sd, per wall regime.

Run: python3 -m uv run python benchmarks/design_regimes.py --result FIT.nc
     --candidates CANDIDATES.toml --out DIR [--repeat LABEL] [--realisations 3]
     [--workers 2]

Ranks the candidates with ``bayes-rheo design`` (100 draws), then for the top-ranked
candidate, a middle one and a repeat of a fitted run (``--repeat``, or the candidate
nearest the cell's own pressure and wall speed) makes the run real from
``--realisations`` posterior draws each (:func:`bayes_rheo.simulate.candidate_run`: the
operating point the design says the cell reaches, the observation noise of the
simulation spec), refits the result's datasets plus that run with the result's spec
(the default sampler settings: until converged) as tasks on the batch layer (Dask,
``--workers`` single-threaded processes; resumable: rerun the command to finish), and
prints, per candidate and parameter (mu_s, A, b of the candidate's type), the predicted
sd of log theta (averaged over 100 draws, and at each simulated draw), the realised
one, their ratio, whether the truth lies inside the refit's 94% HDI, the wall regime of
the simulated run and the regime the refit's ``auto`` rule called. The target: every
ratio within 1.5x either way.
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse
import dataclasses
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

from bayes_rheo.analysis.design import design, format_design  # noqa: E402
from bayes_rheo.batch.core import Task, read_record, run  # noqa: E402
from bayes_rheo.io.candidates import Candidate, load_candidates  # noqa: E402
from bayes_rheo.io.results import load  # noqa: E402
from bayes_rheo.problem.operating import RANKED  # noqa: E402

FUNC = "design_regimes:refit_with_run"


def refit_with_run(
    result: str, candidate: dict, draw: int, seed: int, model: str | None = None
) -> dict:
    """Make ``candidate`` real from posterior draw ``draw`` and refit (worker side).

    The refit's spec is ``model`` (a spec name or file), by default the result's.
    """
    import arviz as az

    from bayes_rheo import simulate
    from bayes_rheo.analysis.summary import convergence
    from bayes_rheo.forward import physics as ph
    from bayes_rheo.inference.fit import fit
    from bayes_rheo.io.datasets import load_datasets
    from bayes_rheo.io.results import StoredResult
    from bayes_rheo.io.spec import load_spec
    from bayes_rheo.problem.observation import inner_wall_regimes

    dt = load(result)
    spec = StoredResult(dt).spec if model is None else load_spec(model)
    cand = Candidate(**candidate)
    sim = simulate.candidate_run(dt, cand, draw=draw, seed=seed, name="candidate")
    t = sim.truth
    mu_w = t["S0"] / t["P"]
    g_loc = float(ph.local_fluidity(mu_w, mu_s=t["mu_s"], b=t["b"], T=ph.microscopic_time(
        sim.meta["d"], sim.meta["rho"], t["P"])))  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        datasets = StoredResult(dt).datasets
        sim.write(tmp / "new" / "candidate")
        new = load_datasets([tmp / "new" / "candidate"])
        called = {w.dataset: w for w in inner_wall_regimes(new, spec)}["candidate"]
        refit = fit(
            [*datasets, *new], spec, seed=seed, progress="quiet", posterior_predictive=False,
            nuts={"cores": 1},
        )  # fmt: skip
    particle = sim.meta["particle"]
    post = refit["posterior"]
    out = {
        "draw": draw,
        "truth_wall_ratio": t["S0"] / (t["mu_s"] * t["P"]),
        "truth_g_i_over_g_loc": t["g_i"] / g_loc if g_loc > 0 else None,
        "truth_local": bool(g_loc > 0 and abs(t["g_i"] / g_loc - 1) < 1e-6),
        "called": called.regime,
        "called_why": called.reason,
        "converged": bool(convergence(refit)["converged"]),
        "divergences": int(refit["sample_stats"]["diverging"].sum()),
        "draws_per_chain": int(post.sizes["draw"]),
        "p_local": float(post["wall_local_probability"].sel(either_wall="candidate").mean())
        if "wall_local_probability" in post
        and "candidate" in post["wall_local_probability"].coords["either_wall"].values
        else None,
    }
    for p in RANKED:
        x = post[p].sel(particle=particle)
        lo, hi = (float(v) for v in np.asarray(az.hdi(x, prob=0.94)).ravel())
        out[p] = {
            "realised_sd_log": float(np.log(x).std()),
            "truth": float(t[p]),
            "mean": float(x.mean()),
            "in_hdi94": bool(lo <= t[p] <= hi),
        }
    return out


def pick(rows, repeat_label):
    """The top, a middle and a repeat candidate (distinct, in that order)."""
    top = rows[0]
    same = [r for r in rows if r["particle"] == top["particle"] and r["cell"] == top["cell"]]
    if repeat_label is not None:
        repeat = next(r for r in rows if r["label"] == repeat_label)
    else:
        repeat = min(
            same,
            key=lambda r: abs(np.log(r["wall_speed_over_d"] / r["cell_wall_speed_over_d"])),
        )
    rest = [r for r in rows if r["label"] not in (top["label"], repeat["label"])]
    middle = rest[len(rest) // 2]
    return {"top": top, "middle": middle, "repeat": repeat}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--result", type=Path, required=True)
    parser.add_argument("--candidates", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--repeat", default=None, help="label of the repeat candidate")
    parser.add_argument("--realisations", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", default=None, help="the refits' spec (default: the result's)")
    parser.add_argument(
        "--roles", nargs="+", default=["top", "middle", "repeat"], help="which candidates"
    )
    args = parser.parse_args()
    dt = load(args.result)
    cands = {c.label: c for c in load_candidates(args.candidates)}
    rows = design(dt, list(cands.values()), target=("b",))
    print(format_design(rows, ("b",)))
    chosen = {role: row for role, row in pick(rows, args.repeat).items() if role in args.roles}
    n = dt["posterior"].sizes["chain"] * dt["posterior"].sizes["draw"]
    draws = np.random.default_rng(args.seed).choice(n, size=args.realisations, replace=False)
    tasks = []
    for role, row in chosen.items():
        cand = dataclasses.asdict(cands[row["label"]])
        for k, draw in enumerate(draws):
            kwargs = {"result": str(args.result.resolve()), "candidate": cand,
                      "draw": int(draw), "seed": args.seed + k, "model": args.model}  # fmt: skip
            tasks.append(Task(f"{role}-{k}", FUNC, kwargs))
    # the workers import this file's task function
    os.environ["PYTHONPATH"] = os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])
    sys.path.insert(0, str(HERE))
    report = run(tasks, args.out, workers=args.workers, progress=print)
    print(report)
    lines = ["| candidate | rank | control, wall (design) | parameter | predicted (100 draws) | "
             "predicted at the draw | realised | predicted / realised | truth -> posterior mean | "
             "truth in 94% HDI | "
             "run's wall: truth / refit's call | refit |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for role, row in chosen.items():
        cand = cands[row["label"]]
        records = [read_record(args.out, f"{role}-{k}") for k in range(len(draws))]
        done = [r["result"] for r in records if r and r.get("status") == "done"]
        if not done:
            continue
        at = [design(dt, [cand], target=("b",), draw_index=[r["draw"]])[0] for r in done]
        wall = "local" if row["local_fraction"] and row["local_fraction"] > 0.5 else "latent"
        truth_wall = "/".join(
            "local"
            if r["truth_local"]
            else f"latent (g_i/g_loc {r['truth_g_i_over_g_loc']:.2g})"
            if r["truth_g_i_over_g_loc"] is not None
            else "latent (below yield)"
            for r in done
        )
        calls = "/".join(
            r["called"] + (f" P(local) {r['p_local']:.2f}" if r.get("p_local") is not None else "")
            for r in done
        )
        refit = "/".join(
            f"{'ok' if r['converged'] else 'NOT converged'} {r['divergences']} div" for r in done
        )
        for p in RANKED:
            realised = np.array([r[p]["realised_sd_log"] for r in done])
            at_draw = np.array([a[f"sd_predicted_{p}"] for a in at], dtype=float)
            ratio = at_draw / realised
            inside = sum(r[p]["in_hdi94"] for r in done)
            lines.append(
                f"| {row['label']} ({role}) | {row['rank']} | {row['control']}, {wall} | {p} | "
                f"{row[f'sd_predicted_{p}']:.3f} | "
                + ", ".join(f"{x:.3f}" for x in at_draw) + " | "
                + ", ".join(f"{x:.3f}" for x in realised) + " | "
                + ", ".join(f"{x:.2f}" for x in ratio) + " | "
                + ", ".join(f"{r[p]['truth']:.3g} -> {r[p]['mean']:.3g}" for r in done)
                + f" | {inside} of {len(done)} | "
                f"{truth_wall} / {calls} | {refit} |"
            )  # fmt: skip
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Model recovery: which rheology a comparison prefers on data each rheology made.

For every generating rheology (the cooperative model with nu = 1/2, 0.35 and 0.7, the
gradient model, the local law), design (``data/flowing.toml``: walls that yield;
``data/creeping.toml``: rate-controlled creep) and seed, the scenario's particle types
are switched to that rheology, the data simulated, and four specs fitted to them:
``cooperative`` (nu = 1/2), ``free_exponent``, ``gradient`` and ``local``. What the
comparison prefers is :func:`bayes_rheo.analysis.loo.rheology_preference`'s reading of
PSIS-LOO over whole datasets (else over rings where that level is unreliable), the best
rheology when it leads the next by more than 2 se of the difference, else "undecided";
an unconverged fit makes the replicate "unconverged", counted apart. The cooperative
model with a free exponent nests nu = 1/2: data with nu = 1/2 that prefer it are
counted as the cooperative model's, data with nu away from 1/2 need it.

The gradient generator takes ``A_gradient = A / sqrt(mu_s)`` (the same length below
yield as the scenario's cooperative A, RHEOLOGIES.md section 1); the local one has no
nonlocal term (``rheology = "local"`` in the simulator).

Each replicate's outcome is written to ``--out/{design}-{generator}-{seed}.json`` as it
finishes, and a rerun skips the replicates already there: the full table (5 x 2 x 10
replicates, four fits each, 2-4 minutes a fit on 2 cores) is a night's batch job.

Run: python3 -m uv run python benchmarks/model_recovery.py [--seeds 10] [--designs flowing
creeping] [--generators ...] [--out benchmarks/results/model_recovery]
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse
import copy
import json
import math
import tempfile
import time
from pathlib import Path

from bayes_rheo import api
from bayes_rheo.analysis.loo import rheology_preference
from bayes_rheo.analysis.summary import enough_draws
from bayes_rheo.io._atomic import atomic_path
from bayes_rheo.simulate import load_scenario, simulate_all

ROOT = Path(__file__).resolve().parent.parent
DESIGNS = {"flowing": ROOT / "data" / "flowing.toml", "creeping": ROOT / "data" / "creeping.toml"}
#: Generating rheology: the particle keys it sets (None: the scenario's own A).
GENERATORS = {
    "cooperative": {"rheology": "cooperative", "nu": None},
    "nu=0.35": {"rheology": "cooperative", "nu": 0.35},
    "nu=0.7": {"rheology": "cooperative", "nu": 0.7},
    "gradient": {"rheology": "gradient", "nu": None},
    "local": {"rheology": "local", "nu": None},
}
#: The fitted specs and the rheology label each stands for in the table.
SPECS = ("cooperative", "free_exponent", "gradient", "local")
LABELS = {
    "cooperative (nu = 1/2)": "cooperative",
    "cooperative, nu free": "nu free",
    "gradient": "gradient",
    "local": "local",
}
#: What counts as the right answer for each generator.
TRUTH = {
    "cooperative": {"cooperative", "nu free"},
    "nu=0.35": {"nu free"},
    "nu=0.7": {"nu free"},
    "gradient": {"gradient"},
    "local": {"local"},
}


def scenario(design: str, generator: str, seed: int) -> dict:
    """The design's scenario with every particle type switched to ``generator``."""
    spec = copy.deepcopy(load_scenario(DESIGNS[design]))
    spec["seed"] = int(spec["seed"]) + seed
    keys = GENERATORS[generator]
    for particle in spec["particle"].values():
        particle["rheology"] = keys["rheology"]
        particle.pop("nu", None)
        if keys["nu"] is not None:
            particle["nu"] = keys["nu"]
        if keys["rheology"] == "gradient":
            particle["A"] = particle["A"] / math.sqrt(particle["mu_s"])
    return spec


def preferred(fits: dict) -> tuple[str, str]:
    """The rheology the comparison prefers (or "undecided"), and its sentence."""
    pref = rheology_preference(fits)
    for level in ("datasets", "rings"):
        rows = pref["loo"][level]
        if all(r.get("reliable", True) for r in rows):
            break
    else:
        return "undecided", f"PSIS-LOO unreliable at both levels: {pref['sentence']}"
    best, second = rows[0], rows[1]
    if second["elpd_diff"] > 2.0 * second["dse"]:
        return LABELS[best["model"]], f"{level}: {pref['sentence']}"
    return "undecided", f"{level}: {pref['sentence']}"


def replicate(design: str, generator: str, seed: int, *, tune: int) -> dict:
    """Simulate one replicate and fit the four specs; return its outcome."""
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folders = []
        for name, sim in simulate_all(scenario(design, generator, seed)).items():
            sim.write(Path(tmp) / name)
            folders.append(Path(tmp) / name)
        datasets = api.load_datasets(folders)
        fits, converged = {}, {}
        for spec in SPECS:
            result = api.fit(datasets, spec, seed=seed, tune=tune, progress="quiet",
                             posterior_predictive=False)  # fmt: skip
            fits[spec] = result.tree
            converged[spec] = enough_draws(result.tree)[0]
    outcome, sentence = preferred(fits)
    if not all(converged.values()):
        outcome = "unconverged"
    return {
        "design": design, "generator": generator, "seed": seed, "preferred": outcome,
        "converged": converged, "sentence": sentence,
        "seconds": round(time.perf_counter() - start, 1),
    }  # fmt: skip


def table(records: list[dict], generators, designs) -> str:
    """The confusion table: rows the generator, columns what the comparison preferred."""
    columns = ["cooperative", "nu free", "gradient", "local", "undecided", "unconverged"]
    lines = []
    for design in designs:
        lines.append(f"{design}: generator \\ preferred " + " ".join(f"{c:>11}" for c in columns))
        for gen in generators:
            mine = [r for r in records if r["design"] == design and r["generator"] == gen]
            counts = [sum(r["preferred"] == c for r in mine) for c in columns]
            right = sum(r["preferred"] in TRUTH[gen] for r in mine)
            lines.append(
                f"  {gen:<28}" + " ".join(f"{n:>11}" for n in counts)
                + f"   right {right} of {len(mine)}"
            )  # fmt: skip
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--designs", nargs="+", default=list(DESIGNS), choices=list(DESIGNS))
    parser.add_argument(
        "--generators", nargs="+", default=list(GENERATORS), choices=list(GENERATORS)
    )
    parser.add_argument("--tune", type=int, default=api.TUNE)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/model_recovery")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    records = []
    for design in args.designs:
        for gen in args.generators:
            for seed in range(args.seeds):
                path = args.out / f"{design}-{gen}-{seed}.json"
                if not path.exists():
                    record = replicate(design, gen, seed, tune=args.tune)
                    with atomic_path(path) as tmp:
                        Path(tmp).write_text(json.dumps(record, indent=1))
                    print(f"{design} {gen} seed {seed}: {record['preferred']} "
                          f"({record['seconds']} s)", flush=True)  # fmt: skip
                records.append(json.loads(path.read_text()))
    print(table(records, args.generators, args.designs))


if __name__ == "__main__":
    main()

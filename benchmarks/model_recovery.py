"""Model recovery: which rheology a comparison prefers on data each rheology made.

For every generating rheology (the cooperative model with nu = 1/2, 0.35 and 0.7, the
gradient model, the local law), design (``data/flowing.toml``: walls that yield;
``data/creeping.toml``: rate-controlled creep) and seed, the scenario's particle types
are switched to that rheology, the data simulated, and four specs fitted to them:
``cooperative`` (nu = 1/2), ``free_exponent``, ``gradient`` and ``local``. What the
comparison prefers is :func:`bayes_rheo.analysis.loo.rheology_preference`'s reading of
PSIS-LOO over whole datasets (else over rings, moment matched where Pareto k is above
ArviZ's threshold, where that level is unreliable or has fewer than ``MIN_DATASETS``): the rheologies within 2 se of the best, one of them or
the cooperative model at nu = 1/2 and free together, else "undecided" (:func:`outcome`);
a replicate where a fit that did not converge is among those the answer rests on is
"unconverged", counted apart. The cooperative
model with a free exponent nests nu = 1/2: data with nu = 1/2 that prefer it are
counted as the cooperative model's, data with nu away from 1/2 need it.

The gradient generator takes ``A_gradient = A / sqrt(mu_s)`` (the same length below
yield as the scenario's cooperative A, RHEOLOGIES.md section 1); the local one has no
nonlocal term (``rheology = "local"`` in the simulator).

Each design keeps one particle type at its two pressures (``TYPES``; ``--all-types`` the
scenario's four): 110-230 s a replicate on 2 cores, ~15 min for the local generator's on
the flowing design, whose gradient and cooperative fits drive A into the prior's tail
and are stopped as hopeless (``HOPELESS_R_HAT``; BENCHMARKS.md, "Model recovery"). Each
replicate's outcome is written to ``--out/{design}-{generator}-{seed}.json`` as it
finishes (per level, every rheology's lead behind the best, its se, Pareto-k counts
after moment matching and how many were matched), and a rerun skips the replicates
already there; seeds run outermost, so a run stopped early has every generator at the
same seeds. Two processes, one per design (``--designs``), keep both cores busy through
each fit's single-threaded phases.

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
from bayes_rheo.analysis.loo import leading, not_told_apart, readable, rheology_preference
from bayes_rheo.analysis.summary import CHECK_EVERY, diagnostics, enough_draws
from bayes_rheo.inference.fit import fit as sample
from bayes_rheo.inference.moment_match import ring_loos
from bayes_rheo.io._atomic import atomic_path
from bayes_rheo.simulate import load_scenario, simulate_all

ROOT = Path(__file__).resolve().parent.parent
DESIGNS = {"flowing": ROOT / "data" / "flowing.toml", "creeping": ROOT / "data" / "creeping.toml"}
#: The particle types each design keeps by default: one type at two pressures, so that a
#: replicate's four fits take minutes, not an hour (``--all-types``: the scenario's four).
TYPES = {"flowing": ["nylon-circle"], "creeping": ["nylon-pentagon"]}
#: Fewest datasets a level needs to be read: its se is a variance over them.
MIN_DATASETS = 5
#: Most draws per chain of a fit (``bayes-rheo fit``'s): one that has not converged by then
#: is recorded as such.
DRAWS = api.MAX_DRAWS
#: A fit whose worst R-hat is still above HOPELESS_R_HAT after HOPELESS_AFTER draws per
#: chain is stopped there, unconverged (the gradient model on local-law data: R-hat 1.5
#: after 3000 draws, 34 min of the two cores, A in the prior's tail).
HOPELESS_R_HAT = 1.1
HOPELESS_AFTER = 500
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
#: The spec each comparison label comes from.
SPEC_OF = {
    "cooperative (nu = 1/2)": "cooperative",
    "cooperative, nu free": "free_exponent",
    "gradient": "gradient",
    "local": "local",
}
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


def scenario(design: str, generator: str, seed: int, types=None) -> dict:
    """The design's scenario with every particle type switched to ``generator``.

    ``types`` keeps only those particle types and their datasets (default: all).
    """
    spec = copy.deepcopy(load_scenario(DESIGNS[design]))
    spec["seed"] = int(spec["seed"]) + seed
    if types:
        spec["particle"] = {k: v for k, v in spec["particle"].items() if k in types}
        spec["dataset"] = [d for d in spec["dataset"] if d["particle"] in types]
    keys = GENERATORS[generator]
    for particle in spec["particle"].values():
        particle["rheology"] = keys["rheology"]
        particle.pop("nu", None)
        if keys["nu"] is not None:
            particle["nu"] = keys["nu"]
        if keys["rheology"] == "gradient":
            particle["A"] = particle["A"] / math.sqrt(particle["mu_s"])
    return spec


def leads(fits: dict) -> tuple[dict, str]:
    """Per level, every rheology's lead behind the best, its se and Pareto k, best first.

    Ring-level LOO moment matched where Pareto k is above ArviZ's threshold
    (:func:`bayes_rheo.inference.moment_match.ring_loos`); read whether or not the level
    is reliable (:func:`outcome` decides what counts); with the comparison's sentence.
    """
    pref = rheology_preference(fits, rings=ring_loos(fits))
    lead = {}
    for level in ("datasets", "rings"):
        rows = pref["loo"][level]
        lead[level] = {
            "rows": [
                {"model": LABELS[r["model"]], "diff": round(r["elpd_diff"], 2),
                 "dse": round(r["dse"], 2), "n_bad_k": r["n_bad_k"], "n": r["n"],
                 "matched": r.get("matched", 0)}
                for r in rows
            ],
            "reliable": readable(rows),
            "not_told_apart": [LABELS[m] for m in not_told_apart(rows)],
        }  # fmt: skip
    return lead, pref["sentence"]


#: The columns of the confusion table: one rheology preferred, the cooperative family
#: (nu = 1/2 and nu free not told apart, both preferred over the rest), or neither.
NESTED = "cooperative or nu free"


def outcome(record: dict) -> str:
    """What the comparison prefers in a replicate: a rheology, NESTED, "undecided", "unconverged".

    The datasets level where it has ``MIN_DATASETS`` datasets and PSIS-LOO is reliable
    there, else the rings level (:func:`bayes_rheo.analysis.loo.readable`, on the
    stored rows). The rheologies the data do not set apart from the best (within 2 se,
    :func:`bayes_rheo.analysis.loo.not_told_apart`) are what it prefers: one of them, or
    the cooperative model at nu = 1/2 and free together (NESTED: LOO does not weigh a
    nested exponent; the exponent verdict does); any other set, or no reliable level, is
    "undecided". "unconverged" where a fit that did not converge is among those not told
    apart, or is the nearest other behind a preference: a fit far behind does not move it.
    The ring level's se treats the rings of a profile as independent, though they share
    its nuisance parameters: how far that misleads is what the wrong answers count.
    """
    levels = {lv: [_row(r) for r in record["lead"][lv]["rows"]] for lv in ("datasets", "rings")}
    enough = {"datasets": levels["datasets"][0]["n"] >= MIN_DATASETS, "rings": True}
    level = next((lv for lv in ("datasets", "rings") if enough[lv] and readable(levels[lv])), None)
    if level is None:
        return "undecided"
    rows = levels[level]
    group = set(not_told_apart(rows))
    rests_on = {r["model"] for r in leading(rows)}
    label = {spec: LABELS[name] for name, spec in SPEC_OF.items()}
    unconverged = {label[spec] for spec, ok in record["converged"].items() if not ok}
    answer = next(iter(group)) if len(group) == 1 else None
    if group == {"cooperative", "nu free"}:
        answer = NESTED
    # an unconverged fit among those not told apart voids the answer; one just behind
    # voids a preference (it might join them), not an "undecided" (it cannot decide it)
    if unconverged & group or (answer and unconverged & rests_on):
        return "unconverged"
    return answer or "undecided"


def _row(stored: dict) -> dict:
    """A stored row of a level as :mod:`bayes_rheo.analysis.loo` reads it."""
    return {**stored, "elpd_diff": stored["diff"]}


def until_converged_or_hopeless(trace) -> tuple[bool, str]:
    """``bayes-rheo fit``'s rule (:func:`enough_draws`), or stop a fit that is hopeless."""
    done, line = enough_draws(trace)
    n = trace["posterior"].sizes["draw"]
    if done or n < HOPELESS_AFTER:
        return done, line
    r_hat = float(diagnostics(trace, group_scales=True)["r_hat"].max())
    if r_hat > HOPELESS_R_HAT:
        return True, f"stopped at {n} draws, R-hat > {HOPELESS_R_HAT}: {line}"
    return False, line


def replicate(
    design: str, generator: str, seed: int, *, tune: int, draws: int = DRAWS, types=None
) -> dict:
    """Simulate one replicate and fit the four specs; return its outcome."""
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folders = []
        for name, sim in simulate_all(scenario(design, generator, seed, types)).items():
            sim.write(Path(tmp) / name)
            folders.append(Path(tmp) / name)
        datasets = api.load_datasets(folders)
        fits, converged, why, seconds = {}, {}, {}, {}
        for spec in SPECS:
            t0 = time.perf_counter()
            tree = sample(
                datasets, api.load_spec(spec), draws=draws, tune=tune, chains=api.CHAINS,
                seed=seed, progress="quiet", until=until_converged_or_hopeless,
                check_every=CHECK_EVERY, posterior_predictive=False,
            )  # fmt: skip
            fits[spec] = tree
            converged[spec], why[spec] = enough_draws(tree)
            seconds[spec] = round(time.perf_counter() - t0, 1)
    lead, sentence = leads(fits)
    record = {
        "design": design, "generator": generator, "seed": seed,
        "converged": converged, "unconverged_why": {k: why[k] for k in why if not converged[k]},
        "types": types, "sentence": sentence, "lead": lead, "fit_seconds": seconds,
        "seconds": round(time.perf_counter() - start, 1),
    }  # fmt: skip
    record["preferred"] = outcome(record)
    return record


RHEOLOGIES = ["cooperative", "nu free", "gradient", "local"]
#: What each preference means: the rheologies it keeps.
KEEPS = {**{r: {r} for r in RHEOLOGIES}, NESTED: {"cooperative", "nu free"}}


def table(records: list[dict], generators, designs) -> str:
    """The confusion table, rows the generator, and where the undecided come from.

    A preference is right where every rheology it keeps is the generator's (TRUTH),
    wrong where it keeps none of them ("undecided": the lead within 2 se, or PSIS-LOO
    unreliable at both levels, counted apart as is "unconverged"). Then, not a
    preference, the ring level's leader whatever its Pareto k.
    """
    columns = [*RHEOLOGIES, NESTED, "undecided", "unconverged"]
    lines = []
    for design in designs:
        lines.append(f"{design}: generator \\ preferred " + " ".join(f"{c:>11}" for c in columns))
        widths = [max(11, len(c)) for c in columns]
        for gen in generators:
            mine = [r for r in records if r["design"] == design and r["generator"] == gen]
            got = [outcome(r) for r in mine]
            counts = [sum(g == c for g in got) for c in columns]
            right = sum(g in KEEPS and KEEPS[g] <= TRUTH[gen] for g in got)
            wrong = sum(g in KEEPS and not KEEPS[g] & TRUTH[gen] for g in got)
            lines.append(
                f"  {gen:<28}" + " ".join(f"{n:>{w}}" for n, w in zip(counts, widths, strict=True))
                + f"   right {right}, wrong {wrong} of {len(mine)}"
            )  # fmt: skip
    lines.append("")
    lines.append("Not a preference: the ring level's leader whatever its Pareto k, and the "
                 "replicates whose rings were reliable (after moment matching)")  # fmt: skip
    for design in designs:
        lines.append(f"{design}: generator \\ leads   " + " ".join(f"{c:>11}" for c in RHEOLOGIES))
        for gen in generators:
            mine = [r for r in records if r["design"] == design and r["generator"] == gen]
            cells = [sum(r["lead"]["rings"]["rows"][0]["model"] == c for r in mine)
                     for c in RHEOLOGIES]  # fmt: skip
            reliable = sum(readable([_row(x) for x in r["lead"]["rings"]["rows"]]) for r in mine)
            lines.append(
                f"  {gen:<28}" + " ".join(f"{c:>11}" for c in cells)
                + f"   rings reliable in {reliable} of {len(mine)}"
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
    parser.add_argument(
        "--draws", type=int, default=DRAWS, help="most draws per chain of a fit (until converged)"
    )
    parser.add_argument(
        "--all-types", action="store_true", help="keep every particle type of the design"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/model_recovery")
    args = parser.parse_args(argv)
    if args.all_types and args.out == parser.get_default("out"):
        args.out = args.out.with_name(args.out.name + "-all-types")
    args.out.mkdir(parents=True, exist_ok=True)
    records = []
    # seeds outermost: a run stopped early has every generator at the same seeds
    for seed in range(args.seeds):
        for design in args.designs:
            for gen in args.generators:
                path = args.out / f"{design}-{gen}-{seed}.json"
                if not path.exists():
                    types = None if args.all_types else TYPES[design]
                    record = replicate(
                        design, gen, seed, tune=args.tune, draws=args.draws, types=types
                    )
                    with atomic_path(path) as tmp:
                        Path(tmp).write_text(json.dumps(record, indent=1))
                    print(f"{design} {gen} seed {seed}: {record['preferred']} "
                          f"({record['seconds']} s)", flush=True)  # fmt: skip
                records.append(json.loads(path.read_text()))
    print(table(records, args.generators, args.designs))


if __name__ == "__main__":
    main()

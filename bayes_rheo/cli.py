"""Command-line interface ``bayes-rheo``: a thin layer over the library."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from bayes_rheo import __version__
from bayes_rheo.io.resources import shipped

BUNDLED_DATA = shipped("data")


def _validate(args: argparse.Namespace) -> int:
    from bayes_rheo.io.datasets import validate

    paths = args.paths or [BUNDLED_DATA]
    problems = validate(paths)
    for problem in problems:
        print(problem, file=sys.stderr)
    if problems:
        print(f"{len(problems)} problem(s) found", file=sys.stderr)
        return 1
    from bayes_rheo.io.datasets import load_datasets

    datasets = load_datasets(paths)
    for ds in datasets:
        print(f"ok  {ds.name}  ({ds.particle}, {len(ds.r)} rings)  {ds.path}")
    return 0


def _profiles(args: argparse.Namespace) -> int:
    import time

    from bayes_rheo import tracks

    cell = tracks.load_cell(args.cell)
    t = time.perf_counter()
    df = tracks.load_tracks(args.tracks)
    linked = "particle" not in df.columns
    print(
        f"read {len(df)} positions in {df['frame'].nunique()} frames from {args.tracks} "
        f"({time.perf_counter() - t:.1f} s)",
        file=sys.stderr,
    )
    if linked:
        t = time.perf_counter()
        df = tracks.link(df, cell)
        print(
            f"linked into {df['particle'].nunique()} tracks with trackpy "
            f"(search_range {cell.tracks.search_range:g} d, memory {cell.tracks.memory}; "
            f"{time.perf_counter() - t:.1f} s)",
            file=sys.stderr,
        )
    t = time.perf_counter()
    prof = tracks.make_profiles(df, cell, linked=linked)
    for message in prof.messages:
        print(f"note: {message}", file=sys.stderr)
    out = tracks.write_dataset(args.out, prof, cell, source=Path(args.tracks).name)
    tr = prof.tracking
    print(
        f"wrote {out}: {len(prof.table)} rings of {tr['ring_width']:.3g} m, blocks of "
        f"{tr['block_frames']} frames, positional noise {tr['positional_noise']:.2g} m, "
        f"tracking floor {tr['floor']:.2g} m/s ({time.perf_counter() - t:.1f} s)"
    )
    return 0


def _sbc(args: argparse.Namespace) -> int:
    from bayes_rheo.batch import run, sbc
    from bayes_rheo.io.datasets import load_datasets
    from bayes_rheo.io.spec import DEFAULT_MODEL, load_spec

    spec = str(args.model or DEFAULT_MODEL)
    load_spec(spec)  # a bad spec is reported here, not on every worker
    design = [str(ds.path) for ds in load_datasets(args.design or [BUNDLED_DATA])]
    work = sbc.tasks(
        spec, design, args.replications, draws=args.draws, tune=args.tune,
        chains=args.chains, thin_to=args.thin_to, seed=args.seed,
    )  # fmt: skip
    where = (
        "in this process"
        if args.serial
        else f"on {args.scheduler}"
        if args.scheduler
        else f"on a local cluster of {args.workers or 'one worker per core'}"
    )
    print(
        f"sbc: {args.replications} replications of {spec} on {len(design)} dataset(s), "
        f"{args.chains} chain(s) x ({args.tune} + {args.draws}) each, {where}; results in "
        f"{args.out}",
        file=sys.stderr,
    )
    report = run(
        work, args.out, workers=args.workers, scheduler=args.scheduler, serial=args.serial,
        progress=lambda line: print(line, file=sys.stderr, flush=True),
    )  # fmt: skip
    print(f"sbc: {report.line()}")
    for key in report.failed:
        print(f"  {key}: {report.records[key].get('error', 'lost')}", file=sys.stderr)
    summary = sbc.summarize(args.out)
    if summary["replications"]:
        lo, hi = summary["band_99"]
        print(
            f"ranks of {summary['replications']} replications among up to "
            f"{summary['thin_to']} draws (fewer where the ESS is smaller), 10 bins, 99% "
            f"binomial band [{lo:.0f}, {hi:.0f}]:"
        )
        for name, q in summary["quantities"].items():
            flag = f"  {q['outside_band_99']} bin(s) outside" if q["outside_band_99"] else ""
            if q["ess_below_9"]:
                flag += f"  ESS < 9 in {q['ess_below_9']} replication(s)"
            print(
                f"  {name:<28} {q['counts']}  chi2 p {q['chi2_p']:.3f}  KS p {q['ks_p']:.3f}"
                f"  ESS median {q['ess_bulk_median']:.0f}" + flag
            )
        print(f"report: {Path(args.out) / 'report.json'}, figure: {Path(args.out) / 'ranks.png'}")
    return 1 if report.failed else 0


def _simulate(args: argparse.Namespace) -> int:
    from bayes_rheo import simulate
    from bayes_rheo.io.datasets import load_datasets

    spec = simulate.load_spec(args.spec)
    sims = simulate.simulate_all(spec)
    out = Path(args.out)
    if args.check:
        stale = []
        for name, sim in sims.items():
            folder = out / name
            expected = {
                "meta.toml": simulate.to_toml(sim.meta),
                "profiles.csv": sim.profiles.to_csv(index=False, float_format="%.6e"),
            }
            for file, text in expected.items():
                path = folder / file
                if not path.exists() or path.read_text() != text:
                    stale.append(str(path))
        for path in stale:
            print(f"{path}: differs from a fresh simulation of {args.spec}", file=sys.stderr)
        if stale:
            return 1
        print(f"{len(sims)} datasets in {out} match a fresh simulation of {args.spec}")
        return 0
    for name, sim in sims.items():
        simulate.write_dataset(out / name, sim)
        print(f"wrote {out / name}")
    datasets = load_datasets([out / name for name in sims])
    if not args.no_figure:
        import matplotlib

        matplotlib.use("Agg")
        from bayes_rheo.plots import save_figure, speed_profiles

        target = save_figure(speed_profiles(datasets), out / "speed_profiles.png", dpi=120)
        print(f"wrote {target}")
    return 0


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive whole number, got {value}")
    return value


def _print_summary(dt, fmt: str) -> None:
    import json

    from bayes_rheo.analysis.summary import format_table, judgements, summarize, warnings_for
    from bayes_rheo.io.results import FitResult

    summary = summarize(dt)
    if fmt == "json":
        print(json.dumps(summary, indent=2))
    elif fmt == "csv":
        import csv

        writer = csv.DictWriter(sys.stdout, fieldnames=list(summary["parameters"][0]))
        writer.writeheader()
        writer.writerows(summary["parameters"])
    else:
        print(format_table(summary))
    spec = FitResult.of(dt).spec if "model_spec" in dt.attrs else None
    notes = warnings_for(summary) + judgements(dt, spec)
    for line in notes:
        print(line, file=sys.stderr if fmt != "table" else sys.stdout)


def _fit_with(args: argparse.Namespace, datasets, spec, **options):
    """Run :func:`bayes_rheo.inference.fit.fit` with the sampler flags of ``fit`` / ``compare``."""
    from bayes_rheo.inference.fit import fit

    return fit(
        datasets,
        spec,
        draws=args.draws,
        tune=args.tune,
        chains=args.chains,
        seed=args.seed,
        **options,
    )


def _fit(args: argparse.Namespace) -> int:
    from bayes_rheo.inference.progress import Phases
    from bayes_rheo.io.datasets import load_datasets
    from bayes_rheo.io.results import save
    from bayes_rheo.io.spec import DEFAULT_MODEL, load_spec

    spec = load_spec(args.model or DEFAULT_MODEL)
    datasets = load_datasets(args.datasets or [BUNDLED_DATA])
    print(
        f"fitting {spec.name} to {len(datasets)} dataset(s): "
        + ", ".join(ds.name for ds in datasets)
    )
    phases = Phases("quiet" if args.quiet else ("phases" if args.no_progress else "progress"))
    until = {}
    if not args.fixed_draws:
        from bayes_rheo.analysis.summary import enough_draws

        until = {"until": enough_draws, "check_every": CHECK_EVERY}
    dt = _fit_with(args, datasets, spec, progress=phases, **until)
    if not args.out.parent.exists():
        phases.say(f"creating the folder {args.out.parent}")
    phases.say(f"writing {args.out}")
    out = save(dt, args.out)
    phases.done()
    print(f"wrote {out}")
    _print_summary(dt, "table")
    return 0


#: The figures of ``bayes-rheo plot`` (bayes_rheo.plots.FIGURES, without importing matplotlib).
FIGURE_NAMES = (
    "speed",
    "flow_curve",
    "shear_rate",
    "forest",
    "pair",
    "cooperative_length",
    "fluidity_function",
    "prior_posterior",
)

#: Draws per chain between two checks of whether ``fit`` can stop sampling.
CHECK_EVERY = 100

#: Specs fitted by ``compare --refit``: the hierarchy structures, the local rheology and
#: the inner-wall boundary models.
COMPARISON_SPECS = ("pooled", "shape", "material", "paper", "local", "wall_local", "wall_latent")


def _refit_in_batch(args: argparse.Namespace, pending: dict) -> dict:
    """Fit the pending comparison specs in parallel on the batch layer; load the results."""
    from bayes_rheo.batch import refit, run
    from bayes_rheo.errors import InputError
    from bayes_rheo.io.results import load

    records = args.result.with_name(f"{args.result.stem}.refits")
    work = refit.tasks(
        args.result, load(args.result).attrs["data_hash"], pending, records,
        draws=args.draws, tune=args.tune, chains=args.chains, seed=args.seed,
    )  # fmt: skip
    print(f"fitting {', '.join(pending)} in parallel (records in {records}) ...", file=sys.stderr)
    report = run(
        work, records, workers=args.workers, scheduler=args.scheduler,
        progress=lambda line: print(line, file=sys.stderr, flush=True),
    )  # fmt: skip
    print(f"refits: {report.line()}", file=sys.stderr)
    if report.failed:
        errors = "; ".join(f"{k}: {report.records[k].get('error', 'lost')}" for k in report.failed)
        raise InputError(f"--refit: {len(report.failed)} fit(s) failed: {errors}")
    return {name: load(target) for name, (target, _, _) in pending.items()}


def _compare(args: argparse.Namespace) -> int:
    import json

    from bayes_rheo.analysis.compare import format_report, report
    from bayes_rheo.io.results import is_fit_of, load, load_result, save
    from bayes_rheo.io.spec import MODELS, load_spec

    result = load_result(args.result)
    dt = result.tree
    if "sigma_shape_mu_s" not in dt["posterior"] and "mu_s_population" not in dt["posterior"]:
        print(
            f"note: {args.result} was fitted without a hierarchy on mu_s; contrasts are "
            "between independently fitted particle types",
            file=sys.stderr,
        )
    others = {}
    for path in args.against:
        other = load(path)
        key = other.attrs.get("model_name", path.stem)
        if key in others or key == dt.attrs.get("model_name"):
            key = f"{key} ({path})"
        others[key] = other
    if args.refit:
        from bayes_rheo.forward.observation import same_model_on

        datasets = result.datasets
        pending = {}
        for name in COMPARISON_SPECS:
            target = args.result.with_name(f"{args.result.stem}.{name}{args.result.suffix}")
            spec = load_spec(MODELS / f"{name}.toml")
            if same_model_on(datasets, result.spec, spec):
                print(
                    f"not refitting {name}: on these data it is the fitted model "
                    "(the same inner-wall regime for every dataset)",
                    file=sys.stderr,
                )
                continue
            cached = load(target) if target.exists() else None
            if cached is not None and is_fit_of(cached, datasets, spec):
                others[name] = cached
                print(f"reusing {target}", file=sys.stderr)
                continue
            if args.serial:
                print(f"fitting {name} ...", file=sys.stderr)
                others[name] = _fit_with(
                    args, datasets, spec, progress="phases", posterior_predictive=False
                )
                save(others[name], target)
                print(f"wrote {target}", file=sys.stderr)
            else:
                pending[name] = (target, MODELS / f"{name}.toml", spec)
        if pending:
            others.update(_refit_in_batch(args, pending))
    rep = report(dt, others or None, datasets=result.datasets, force=args.force)
    if args.format == "json":
        print(json.dumps(rep, indent=2))
    else:
        print(format_report(rep))
    return 0


def _design(args: argparse.Namespace) -> int:
    import json

    from bayes_rheo.analysis.design import design, format_design
    from bayes_rheo.io.candidates import load_candidates
    from bayes_rheo.io.results import load

    dt = load(args.result)
    candidates = load_candidates(args.candidates)
    target = tuple(args.target)
    rows = design(dt, candidates, target=target, n_draws=args.draws, seed=args.seed)
    if args.format == "json":
        print(json.dumps({"target": list(target), "candidates": rows}, indent=2))
    else:
        print(format_design(rows, target))
    if args.plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from bayes_rheo import plots
        from bayes_rheo.io._atomic import atomic_path

        fig = plots.design(rows, target[0])
        with atomic_path(args.plot, suffix=args.plot.suffix or ".png") as tmp:
            fig.savefig(tmp, dpi=150)
        plt.close(fig)
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0


def _plot(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")  # files only, whatever the environment's backend
    import matplotlib.pyplot as plt

    from bayes_rheo import plots
    from bayes_rheo.io.results import load_result

    result = load_result(args.result)
    out = args.out or args.result.with_name(f"{args.result.stem}-figures")
    figures = plots.figures(result.tree, result.datasets, n_draws=args.draws, names=args.only)
    if not out.exists():
        print(f"bayes-rheo plot: creating the folder {out}", file=sys.stderr)
    for name, fig in figures.items():
        for suffix in (".png", ".pdf") if args.pdf else (".png",):
            path = plots.save_figure(fig, out / f"{name}{suffix}", dpi=args.dpi)
            print(f"wrote {path}  ({plots.FIGURES[name]})")
        plt.close(fig)
    return 0


def _summary(args: argparse.Namespace) -> int:
    from bayes_rheo.io.results import load

    _print_summary(load(args.result), args.format)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser."""
    parser = argparse.ArgumentParser(
        prog="bayes-rheo",
        description="Bayesian inference of the nonlocal rheology of dense granular flows.",
    )
    parser.add_argument("--version", action="version", version=f"bayes-rheo {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("fit", help="sample the posterior (default: all bundled datasets)")
    p.add_argument("datasets", nargs="*", type=Path, help="dataset folders (default: bundled)")
    p.add_argument(
        "--model",
        type=Path,
        default=None,
        help="model spec: a TOML file or a shipped spec's name (cooperative, the default; "
        "unpooled, pooled, shape, material, paper, local, wall_local, wall_latent)",
    )
    p.add_argument("--out", type=Path, default=Path("results/fit.nc"), help="result file")
    p.add_argument(
        "--draws",
        type=_positive_int,
        default=3000,
        help="draws per chain at most: sampling stops at the first check (every 100 draws) "
        "where every mu_s, A, b and group scale has R-hat <= 1.01 and bulk and tail ESS >= "
        "400 (default 3000)",
    )
    p.add_argument("--fixed-draws", action="store_true", help="draw exactly --draws per chain")
    p.add_argument(
        "--tune", type=_positive_int, default=400, help="warm-up draws per chain (default 400)"
    )
    p.add_argument("--chains", type=_positive_int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no sampler progress (the phase lines on stderr remain)",
    )
    p.add_argument(
        "--quiet", action="store_true", help="nothing on stderr but warnings and errors"
    )
    p.set_defaults(func=_fit)

    p = sub.add_parser("summary", help="posterior summary of mu_s, A, b")
    p.add_argument("result", type=Path)
    p.add_argument("--format", choices=("table", "json", "csv"), default="table")
    p.set_defaults(func=_summary)

    p = sub.add_parser("compare", help="shape versus material: verdict, contrasts, LOO")
    p.add_argument("result", type=Path, help="a hierarchical fit (bayes-rheo fit)")
    p.add_argument(
        "--against", nargs="*", type=Path, default=[], help="fits of other specs, for LOO"
    )
    p.add_argument(
        "--refit",
        action="store_true",
        help="fit " + ", ".join(COMPARISON_SPECS) + " to the result's data for LOO "
        "(saved beside RESULT and reused)",
    )
    p.add_argument("--workers", type=_positive_int, default=None, help="refits: workers")
    p.add_argument("--scheduler", default=None, help="refits: address of a Dask scheduler")
    p.add_argument("--serial", action="store_true", help="refits one after another, here")
    p.add_argument("--draws", type=_positive_int, default=1000)
    p.add_argument("--tune", type=_positive_int, default=1000)
    p.add_argument("--chains", type=_positive_int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--format", choices=("table", "json"), default="table")
    p.add_argument(
        "--force",
        action="store_true",
        help="give the verdict of a fit that has not converged, every line marked unreliable",
    )
    p.set_defaults(func=_compare)

    p = sub.add_parser("design", help="which run next: expected information of candidate runs")
    p.add_argument("result", type=Path, help="a fit (bayes-rheo fit)")
    p.add_argument(
        "--candidates", type=Path, required=True, help="candidate runs (models/candidates.toml)"
    )
    p.add_argument(
        "--target", nargs="+", choices=("mu_s", "A", "b"), default=["b"],
        help="parameters whose information ranks the runs (default b)",
    )  # fmt: skip
    p.add_argument("--draws", type=_positive_int, default=100, help="posterior draws averaged")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--format", choices=("table", "json"), default="table")
    p.add_argument(
        "--plot", type=Path, default=None, help="write the figure (sd against wall speed) here"
    )
    p.set_defaults(func=_design)

    p = sub.add_parser("plot", help="figures of a fit (PNG, optionally PDF)")
    p.add_argument("result", type=Path, help="a fit (bayes-rheo fit)")
    p.add_argument(
        "--out", type=Path, default=None, help="folder (default: RESULT-figures beside RESULT)"
    )
    p.add_argument("--pdf", action="store_true", help="also write PDF")
    p.add_argument("--dpi", type=_positive_int, default=150)
    p.add_argument(
        "--draws", type=_positive_int, default=200, help="posterior draws forward-solved"
    )
    p.add_argument(
        "--only",
        nargs="+",
        choices=FIGURE_NAMES,
        default=None,
        metavar="FIGURE",
        help="some of: " + ", ".join(FIGURE_NAMES),
    )
    p.set_defaults(func=_plot)

    p = sub.add_parser("validate", help="check datasets and report every problem")
    p.add_argument("paths", nargs="*", type=Path, help="dataset folders (default: bundled)")
    p.set_defaults(func=_validate)

    p = sub.add_parser("profiles", help="a dataset folder from particle tracks (trackpy's table)")
    p.add_argument("tracks", type=Path, help="positions per frame: frame, x, y[, particle]")
    p.add_argument("--cell", type=Path, required=True, help="cell file (TOML)")
    p.add_argument("--out", type=Path, required=True, help="the dataset folder to write")
    p.set_defaults(func=_profiles)

    p = sub.add_parser(
        "sbc", help="simulation-based calibration, resumable, on a local or existing Dask cluster"
    )
    p.add_argument("--model", default=None, help="model spec: a TOML file or a shipped name")
    p.add_argument("--design", nargs="*", type=Path, help="dataset folders (default: bundled)")
    p.add_argument("--replications", type=_positive_int, required=True)
    p.add_argument("--out", type=Path, required=True, help="folder of the per-task results")
    p.add_argument("--workers", type=_positive_int, default=None, help="default: core count")
    p.add_argument("--scheduler", default=None, help="address of a running Dask scheduler")
    p.add_argument("--serial", action="store_true", help="no cluster: one task after another")
    p.add_argument("--draws", type=_positive_int, default=1000)
    p.add_argument("--tune", type=_positive_int, default=500)
    p.add_argument("--chains", type=_positive_int, default=1, help="per task (one per core)")
    p.add_argument("--thin-to", type=_positive_int, default=99)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_sbc)

    p = sub.add_parser("simulate", help="regenerate the bundled synthetic datasets")
    p.add_argument("--spec", type=Path, default=None, help="simulation spec (TOML)")
    p.add_argument("--out", type=Path, default=BUNDLED_DATA, help="output folder")
    p.add_argument(
        "--check", action="store_true", help="only check that --out matches a fresh run"
    )
    p.add_argument("--no-figure", action="store_true", help="do not draw speed_profiles.png")
    p.set_defaults(func=_simulate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code.
    """
    args = build_parser().parse_args(argv)
    if getattr(args, "spec", "unset") is None:
        from bayes_rheo.simulate import DEFAULT_SPEC

        args.spec = DEFAULT_SPEC
    from bayes_rheo.batch.core import Interrupted
    from bayes_rheo.errors import InputError

    try:
        return args.func(args)
    except (InputError, FileNotFoundError) as exc:  # anything else is a bug: traceback
        print(f"bayes-rheo {args.command}: {exc}", file=sys.stderr)
        return 1
    except Interrupted as exc:
        print(
            f"bayes-rheo {args.command}: interrupted; {exc.report.line()}; the same command "
            "resumes (finished results are kept)",
            file=sys.stderr,
        )
        return 130


if __name__ == "__main__":
    raise SystemExit(main())

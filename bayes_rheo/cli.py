"""Command-line interface ``bayes-rheo``: parses, calls the library, prints."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from bayes_rheo._version import __version__
from bayes_rheo.io.resources import BUNDLED_DATA

#: The figures of ``bayes-rheo plot`` (bayes_rheo.plots.FIGURES, without importing matplotlib).
FIGURE_NAMES = (
    "speed", "flow_curve", "shear_rate", "forest", "pair", "cooperative_length",
    "fluidity_function", "prior_posterior",
)  # fmt: skip


def _say(line: str) -> None:
    """Write one progress or note line on stderr, at once."""
    print(line, file=sys.stderr, flush=True)


def _plots():
    """Return :mod:`bayes_rheo.plots`, drawing to files only whatever the backend."""
    import matplotlib

    matplotlib.use("Agg")
    from bayes_rheo import plots

    return plots


def _validate(args: argparse.Namespace) -> int:
    from bayes_rheo import api

    problems = api.validate(args.paths or None)
    for problem in problems:
        print(problem, file=sys.stderr)
    if problems:
        print(f"{len(problems)} problem(s) found", file=sys.stderr)
        return 1
    for ds in api.load_datasets(args.paths or None):
        print(f"ok  {ds.name}  ({ds.particle}, {len(ds.r)} rings)  {ds.path}")
    return 0


def _profiles(args: argparse.Namespace) -> int:
    from bayes_rheo import tracks

    _, line = tracks.dataset_from_tracks(args.tracks, args.cell, args.out, say=_say)
    print(line)
    return 0


def _sbc(args: argparse.Namespace) -> int:
    from bayes_rheo.batch import sbc
    from bayes_rheo.io.datasets import load_datasets
    from bayes_rheo.io.spec import DEFAULT_MODEL, load_spec

    spec = str(args.model or DEFAULT_MODEL)
    load_spec(spec)  # a bad spec is reported here, not on every worker
    design = [str(ds.path) for ds in load_datasets(args.design or [BUNDLED_DATA])]
    report, lines = sbc.calibrate(
        spec, design, args.replications, args.out, draws=args.draws, tune=args.tune,
        chains=args.chains, thin_to=args.thin_to, seed=args.seed, workers=args.workers,
        scheduler=args.scheduler, serial=args.serial, say=_say,
    )  # fmt: skip
    print("\n".join([f"sbc: {report.line()}", *lines]))
    return 1 if report.failed else 0


def _simulate(args: argparse.Namespace) -> int:
    from bayes_rheo import simulate
    from bayes_rheo.errors import OptionError
    from bayes_rheo.io.datasets import load_datasets

    out, source = Path(args.out), args.spec or simulate.DEFAULT_SPEC
    scenario = simulate.load_scenario(source)  # its errors name the file
    try:
        sims = simulate.simulate_all(scenario)
    except OptionError as exc:  # a flow the scenario asks for and cannot have: name its file
        raise OptionError(f"{source}: {exc}") from None
    if args.check:
        stale = simulate.stale_datasets(sims, out)
        for path in stale:
            print(f"{path}: differs from a fresh simulation of {source}", file=sys.stderr)
        if not stale:
            print(f"{len(sims)} datasets in {out} match a fresh simulation of {source}")
        return 1 if stale else 0
    for name, sim in sims.items():
        sim.write(out / name)
        print(f"wrote {out / name}")
    if not args.no_figure:
        plots = _plots()
        figure = plots.speed_profiles(load_datasets([out / name for name in sims]))
        path = out / "speed_profiles.png"
        print(f"wrote {plots.save_figure(figure, path, dpi=120, close=True)}")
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
    from bayes_rheo.analysis.summary import render

    text, notes = render(dt, fmt)
    sys.stdout.write(text)
    for line in notes:
        print(line, file=sys.stderr if fmt != "table" else sys.stdout)


def _fit(args: argparse.Namespace) -> int:
    from bayes_rheo import api
    from bayes_rheo.inference.progress import Phases

    spec = api.load_spec(args.model)
    datasets = api.load_datasets(args.datasets or None)
    print(
        f"fitting {spec.name} to {len(datasets)} dataset(s): "
        + ", ".join(ds.name for ds in datasets)
    )
    phases = Phases("quiet" if args.quiet else ("phases" if args.no_progress else "progress"))
    result = api.fit(
        datasets, spec, seed=args.seed, draws=args.draws, tune=args.tune, chains=args.chains,
        until_converged=not args.fixed_draws, progress=phases,
    )  # fmt: skip
    if not args.out.parent.exists():
        phases.say(f"creating the folder {args.out.parent}")
    phases.say(f"writing {args.out}")
    out = result.save(args.out)
    phases.done()
    print(f"wrote {out}")
    _print_summary(result.tree, "table")
    return 0


def _compare(args: argparse.Namespace) -> int:
    from bayes_rheo import api
    from bayes_rheo.io.results import load_rivals

    result = api.load(args.result)
    others = load_rivals(args.against, result)
    if args.refit:
        from bayes_rheo.batch.refit import comparison_fits

        others |= comparison_fits(
            args.result, result, draws=args.draws, tune=args.tune, chains=args.chains,
            seed=args.seed, serial=args.serial, workers=args.workers, scheduler=args.scheduler,
            say=_say,
        )  # fmt: skip
    lodo = None
    if args.exact_lodo and others:
        from bayes_rheo.analysis.loo import k_threshold_text, leading, loo_comparison, readable
        from bayes_rheo.batch.lodo import exact_lodo

        fits = {result.tree.attrs.get("model_name", "result"): result.tree, **others}
        level = loo_comparison(fits)["datasets"]
        if readable(level):
            _say("PSIS-LOO is reliable at the dataset level: no exact leave-one-dataset-out")
        else:
            lead = leading(level)
            _say(
                f"PSIS-LOO is unreliable at the dataset level ({sum(r['n_bad_k'] for r in lead)}"
                f" of the leading fits' {sum(r['n'] for r in lead)} Pareto k > "
                f"{k_threshold_text(lead)}): exact leave-one-dataset-out"
            )
            lodo = exact_lodo(
                args.result, result, fits, draws=args.draws, tune=args.tune,
                chains=args.chains, seed=args.seed, serial=args.serial, workers=args.workers,
                scheduler=args.scheduler, say=_say,
            )  # fmt: skip
    elif args.exact_lodo:
        _say("note: --exact-lodo compares fits: give --refit or --against")
    rep = result.compare(others, force=args.force, lodo=lodo)
    for line in rep.notes:
        _say(line)
    print(rep.to_json() if args.format == "json" else rep)
    if not rep.converged and not args.force:
        _say("note: --force gives the verdict of this unconverged fit, marked unreliable")
    return 0


def _design(args: argparse.Namespace) -> int:
    from bayes_rheo import api
    from bayes_rheo.errors import OptionError

    result = api.load(args.result)
    if args.against is not None:
        if args.target is not None or args.plot is not None:
            raise OptionError(
                "--against ranks by the expected elpd difference of the two fits: "
                "--target and --plot belong to the information ranking, without --against"
            )
        rep = result.discriminate(args.candidates, args.against, draws=args.draws, seed=args.seed)
        for line in rep.notes:
            _say(line)
        print(rep.to_json() if args.format == "json" else rep)
        return 0
    args.target = args.target or ["b"]
    rep = result.design(args.candidates, args.target, draws=args.draws, seed=args.seed)
    for line in rep.notes:
        _say(line)
    print(rep.to_json() if args.format == "json" else rep)
    if args.plot is not None:
        plots = _plots()
        figure = plots.design(rep["candidates"], args.target[0])
        _say(f"wrote {plots.save_figure(figure, args.plot, dpi=150, close=True)}")
    return 0


def _plot(args: argparse.Namespace) -> int:
    from bayes_rheo import api
    from bayes_rheo.errors import OptionError

    plots, result = _plots(), api.load(args.result)
    out = args.out or args.result.with_name(f"{args.result.stem}-figures")
    if args.only is None and "prior" not in result.tree.children:
        _say(f"note: {args.result} has no prior group (an earlier fit): no prior_posterior")
    try:
        figures = result.figures(args.only, draws=args.draws)
    except OptionError as exc:
        raise OptionError(f"{args.result}: {exc}") from None
    if not out.exists():
        print(f"bayes-rheo plot: creating the folder {out}", file=sys.stderr)
    for path in plots.save_figures(figures, out, dpi=args.dpi, pdf=args.pdf):
        print(f"wrote {path}  ({plots.FIGURES[path.stem]})")
    return 0


def _summary(args: argparse.Namespace) -> int:
    from bayes_rheo import api

    _print_summary(api.load(args.result).tree, args.format)
    return 0


def _sampler_flags(p, *, draws: int, tune: int, chains: int, what: str = "", draws_help=""):
    """Add ``--draws``, ``--tune``, ``--chains`` and ``--seed`` with this command's defaults."""
    of = f" ({what})" if what else ""
    p.add_argument(
        "--draws",
        type=_positive_int,
        default=draws,
        help=draws_help or f"draws per chain{of} (default {draws})",
    )
    p.add_argument(
        "--tune",
        type=_positive_int,
        default=tune,
        help=f"warm-up draws per chain{of} (default {tune})",
    )
    p.add_argument(
        "--chains", type=_positive_int, default=chains, help=f"chains{of} (default {chains})"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")


def _cluster_flags(p, what: str) -> None:
    """Add ``--workers``, ``--scheduler`` and ``--serial`` (where the batch of fits runs)."""
    p.add_argument(
        "--workers", type=_positive_int, default=None, help=f"{what}: workers (default: cores)"
    )
    p.add_argument("--scheduler", default=None, help=f"{what}: address of a Dask scheduler")
    p.add_argument("--serial", action="store_true", help=f"{what} one after another, here")


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser."""
    from bayes_rheo import api
    from bayes_rheo.batch.refit import COMPARISON_SPECS
    from bayes_rheo.io.spec import DEFAULT_MODEL, shipped_specs

    parser = argparse.ArgumentParser(
        prog="bayes-rheo",
        description="Bayesian inference of the nonlocal rheology of dense granular flows.",
    )
    parser.add_argument("--version", action="version", version=f"bayes-rheo {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    def command(name: str, func, help: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help)
        p.set_defaults(func=func)
        return p

    def result(p, help="a fit (bayes-rheo fit)") -> None:
        p.add_argument("result", type=Path, help=help)

    def table_or_json(p, *more: str) -> None:
        p.add_argument("--format", choices=("table", "json", *more), default="table")

    def dataset_folders(p, name: str, nargs: str = "*") -> None:
        p.add_argument(name, nargs=nargs, type=Path, help="dataset folders (default: bundled)")

    others = ", ".join(s for s in shipped_specs() if s != DEFAULT_MODEL.stem)
    p = command("fit", _fit, "sample the posterior (default: all bundled datasets)")
    dataset_folders(p, "datasets")
    p.add_argument(
        "--model",
        type=Path,
        default=None,
        help=f"model spec: a TOML file or a shipped spec's name ({DEFAULT_MODEL.stem}, "
        f"the default; {others})",
    )
    p.add_argument("--out", type=Path, default=Path("results/fit.nc"), help="result file")
    _sampler_flags(
        p,
        draws=api.MAX_DRAWS,
        tune=api.TUNE,
        chains=api.CHAINS,
        draws_help="draws per chain at most: "
        "sampling stops at the first check (every 100 draws) where every mu_s, A, b "
        "(nu where free) and group scale has R-hat <= 1.01 and bulk and tail ESS >= 400 "
        f"(default {api.MAX_DRAWS})",
    )
    p.add_argument("--fixed-draws", action="store_true", help="draw exactly --draws per chain")
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no sampler progress (the phase lines on stderr remain)",
    )
    p.add_argument(
        "--quiet", action="store_true", help="nothing on stderr but warnings and errors"
    )

    p = command("summary", _summary, "posterior summary of mu_s, A, b")
    p.add_argument("result", type=Path)
    table_or_json(p, "csv")

    p = command("compare", _compare, "shape versus material: verdict, contrasts, LOO")
    result(p, "a hierarchical fit (bayes-rheo fit)")
    p.add_argument(
        "--against", nargs="*", type=Path, default=[], help="fits of other specs, for LOO"
    )
    p.add_argument(
        "--refit",
        action="store_true",
        help=f"fit {', '.join(COMPARISON_SPECS)} "
        "to the result's data for LOO (saved beside RESULT and reused)",
    )
    p.add_argument(
        "--exact-lodo",
        action="store_true",
        help="where PSIS-LOO is unreliable at the dataset level, leave each dataset out "
        "exactly: one refit per compared fit and dataset, in parallel, resumable (records "
        "in RESULT's stem + .lodo)",
    )
    _cluster_flags(p, "refits")
    _sampler_flags(p, draws=1000, tune=1000, chains=4, what="refits")
    table_or_json(p)
    p.add_argument(
        "--force",
        action="store_true",
        help="give the verdict of a fit that has not converged, every line marked unreliable",
    )

    p = command("design", _design, "which run next: expected information of candidate runs")
    result(p)
    p.add_argument(
        "--candidates", type=Path, required=True, help="candidate runs (models/candidates.toml)"
    )
    p.add_argument(
        "--target",
        nargs="+",
        choices=("mu_s", "A", "b"),
        default=None,
        help="parameters whose information ranks the runs (default b)",
    )
    p.add_argument(
        "--against",
        type=Path,
        default=None,
        metavar="RIVAL",
        help="a fit of another rheology to the same data (e.g. RESULT's .local refit): rank "
        "the runs by the expected elpd difference between the two instead",
    )
    p.add_argument(
        "--draws", type=_positive_int, default=100, help="posterior draws averaged (per model)"
    )
    p.add_argument("--seed", type=int, default=0)
    table_or_json(p)
    p.add_argument(
        "--plot", type=Path, default=None, help="write the figure (sd against wall speed) here"
    )

    p = command("plot", _plot, "figures of a fit (PNG, optionally PDF)")
    result(p)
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

    dataset_folders(
        command("validate", _validate, "check datasets and report every problem"), "paths"
    )

    p = command("profiles", _profiles, "a dataset folder from particle tracks (trackpy's table)")
    p.add_argument("tracks", type=Path, help="positions per frame: frame, x, y[, particle]")
    p.add_argument("--cell", type=Path, required=True, help="cell file (TOML)")
    p.add_argument("--out", type=Path, required=True, help="the dataset folder to write")

    p = command(
        "sbc", _sbc, "simulation-based calibration, resumable, on a local or existing Dask cluster"
    )
    p.add_argument("--model", default=None, help="model spec: a TOML file or a shipped name")
    dataset_folders(p, "--design")
    p.add_argument("--replications", type=_positive_int, required=True)
    p.add_argument("--out", type=Path, required=True, help="folder of the per-task results")
    _cluster_flags(p, "replications")
    _sampler_flags(p, draws=1000, tune=500, chains=1, what="each replication (one per core)")
    p.add_argument("--thin-to", type=_positive_int, default=99)

    p = command("simulate", _simulate, "regenerate the bundled synthetic datasets")
    p.add_argument("--spec", type=Path, default=None, help="simulation spec (TOML)")
    p.add_argument("--out", type=Path, default=BUNDLED_DATA, help="output folder")
    p.add_argument(
        "--check", action="store_true", help="only check that --out matches a fresh run"
    )
    p.add_argument("--no-figure", action="store_true", help="do not draw speed_profiles.png")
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

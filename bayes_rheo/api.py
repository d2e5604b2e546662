"""bayes_rheo from Python: read datasets and specs, fit, and ask the result.

The main job in five lines, with the defaults of ``bayes-rheo fit`` (the default spec,
``models/cooperative.toml``, hierarchical over shape and material; 4 chains, 400 warm-up
draws, then draws until converged)::

    import bayes_rheo as br
    result = br.fit(br.load_datasets(), seed=0)   # the bundled eight datasets
    result.summary()                              # a pandas DataFrame, like az.summary
    print(result.compare())                       # shape versus material: the verdict
    result.save("results/fit.nc")

``br.load(path)`` reads a saved fit back. The command line is calls of these functions,
so a seeded fit gives the same draws from either.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import pandas as pd
import xarray as xr

from bayes_rheo.io import datasets as _datasets
from bayes_rheo.io import results as _results
from bayes_rheo.io import spec as _spec
from bayes_rheo.io.datasets import Dataset, Problem
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.spec import DEFAULT_MODEL, MODELS, ModelSpec

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from bayes_rheo.analysis.reports import CompareReport, DesignReport, DiscriminationReport
    from bayes_rheo.inference.progress import Phases

#: Draws per chain at most: a fit stops at the first check where it has converged.
MAX_DRAWS = 3000
#: Warm-up draws per chain.
TUNE = 400
#: Chains.
CHAINS = 4

#: A file or folder, as this API takes it.
PathLike = str | Path

__all__ = [
    "BUNDLED_DATA", "MODELS", "FitResult", "dataset_from_tracks", "fit", "load",
    "load_datasets", "load_spec", "validate",
]  # fmt: skip


def load_datasets(paths: PathLike | Iterable[PathLike] | None = None) -> list[Dataset]:
    """Read and validate datasets: folders, or folders of them (default: the bundled eight).

    Raises
    ------
    bayes_rheo.io.datasets.DatasetError
        Naming the file, the field or CSV row and what was expected, for every problem.
    """
    return _datasets.load_datasets(BUNDLED_DATA if paths is None else paths)


def validate(paths: PathLike | Iterable[PathLike] | None = None) -> list[Problem]:
    """Every problem of the datasets under ``paths`` (default: the bundled), none raised."""
    return _datasets.validate(BUNDLED_DATA if paths is None else paths)


def dataset_from_tracks(tracks: PathLike, cell: PathLike, out: PathLike, *, say=None) -> Dataset:
    """Make a dataset folder ``out`` from particle positions per frame and a cell file.

    ``tracks`` is trackpy's table (``frame, x, y[, particle]``; unlinked positions are
    linked with trackpy), ``cell`` the cell file (TOML: the run's meta.toml and a
    ``[tracks]`` table). ``say`` gets a line per stage (default: none). Returns the new
    dataset, validated (``bayes-rheo profiles``).
    """
    from bayes_rheo import tracks as _tracks

    written, _ = _tracks.dataset_from_tracks(tracks, cell, out, say=say or (lambda line: None))
    return _datasets.load_dataset(written)


def load_spec(model: PathLike | ModelSpec | None = None) -> ModelSpec:
    """Read a model spec: a TOML file, a shipped spec's name (``"unpooled"``) or the default."""
    if isinstance(model, ModelSpec):
        return model
    return _spec.load_spec(DEFAULT_MODEL if model is None else model)


def fit(
    datasets: Sequence[Dataset] | PathLike | Iterable[PathLike] | None = None,
    model: PathLike | ModelSpec | None = None,
    *,
    seed: int = 0,
    draws: int = MAX_DRAWS,
    tune: int = TUNE,
    chains: int = CHAINS,
    until_converged: bool = True,
    posterior_predictive: bool = True,
    progress: Literal["progress", "phases", "quiet"] | Phases = "progress",
) -> FitResult:
    """Sample the posterior of ``model`` on ``datasets``, as ``bayes-rheo fit`` does.

    Parameters
    ----------
    datasets : sequence of Dataset, or dataset folders, optional
        The data (default: the bundled eight datasets).
    model : path, shipped spec name or ModelSpec, optional
        The model (default: ``models/cooperative.toml``, hierarchical over shape and material).
    seed : int
        Random seed: the same seed, data, model and settings give the same draws, from
        here or from the command line, whatever the compile caches hold.
    draws : int
        Draws per chain; with ``until_converged`` the most that are drawn.
    tune, chains : int
        Warm-up draws per chain, and chains.
    until_converged : bool
        Stop at the first check (every 100 draws per chain) where every mu_s, A, b (nu
        where free) and group scale has R-hat <= 1.01 and bulk and tail ESS >= 400
        (:func:`bayes_rheo.analysis.summary.enough_draws`); else draw exactly ``draws``.
    posterior_predictive : bool
        Also draw the posterior predictive of every observed variable (the figures'
        grey bars and the predictive checks need it).
    progress : {"progress", "phases", "quiet"} or Phases
        What goes to stderr: phase lines and the sampler's progress, phase lines only,
        or nothing.

    Returns
    -------
    FitResult
    """
    from bayes_rheo.analysis.summary import CHECK_EVERY, enough_draws
    from bayes_rheo.inference.fit import fit as sample

    if datasets is None or isinstance(datasets, str | Path):
        datasets = load_datasets(datasets)
    datasets = [ds if isinstance(ds, Dataset) else _datasets.load_dataset(ds) for ds in datasets]
    tree = sample(
        datasets, load_spec(model), draws=draws, tune=tune, chains=chains, seed=seed,
        progress=progress, until=enough_draws if until_converged else None,
        check_every=CHECK_EVERY, posterior_predictive=posterior_predictive,
    )  # fmt: skip
    return FitResult(tree)


def load(path: PathLike, check: bool = True) -> FitResult:
    """Read a fit saved by :meth:`FitResult.save` (or ``bayes-rheo fit``).

    With ``check`` the stored datasets are checked against the data hash they were
    fitted with.
    """
    return FitResult(_results.load(path, check=check), str(path))


class FitResult(_results.StoredResult):
    """A fit: its DataTree (``.tree``, for every ArviZ function), data, spec, and answers.

    Attributes
    ----------
    tree : xarray.DataTree
        Groups posterior, sample_stats, log_likelihood, posterior_predictive,
        observed_data, constant_data, prior, datasets.
    source : str
        Where it came from (a file name), for messages.
    """

    def is_fit_of(
        self, datasets: Sequence[Dataset], model: PathLike | ModelSpec | None = None
    ) -> bool:
        """Whether this is a fit of exactly ``datasets`` under ``model`` (default spec)."""
        return _results.is_fit_of(self.tree, datasets, load_spec(model))

    def summary(self, hdi_prob: float | None = None) -> pd.DataFrame:
        """mu_s, A, b per particle type: mean, sd, HDI, R-hat, ESS (``bayes-rheo summary``).

        Indexed by (parameter, particle). ``attrs["notes"]`` holds the notes printed
        under the table (convergence, weakly identified parameters, inner walls) and
        ``attrs["diagnostics"]`` the sampler's figures.
        """
        from bayes_rheo.analysis import summary as _summary

        prob = _summary.HDI_PROB if hdi_prob is None else hdi_prob
        summary = _summary.summarize(self.tree, hdi_prob=prob)
        frame = pd.DataFrame(summary["parameters"]).set_index(["name", "particle"])
        frame.index.names = ["parameter", "particle"]
        frame.attrs["notes"] = _summary.notes(self.tree, summary)
        frame.attrs["diagnostics"] = summary["diagnostics"]
        return frame

    def compare(
        self,
        against: Mapping[str, xr.DataTree | _results.StoredResult]
        | Iterable[PathLike]
        | None = None,
        force: bool = False,
        lodo: Mapping[str, Mapping[str, Mapping]] | None = None,
        moment_match: bool = True,
    ) -> CompareReport:
        """Shape versus material: the verdict, contrasts, group scales (``bayes-rheo compare``).

        Parameters
        ----------
        against : fits by name, or their files, optional
            Fits of other specs to the same data, for PSIS-LOO and which rheology the
            data prefer.
        force : bool
            Give the verdict of an unconverged fit too, every line marked unreliable.
        lodo : mapping, optional
            Exact leave-one-dataset-out terms of this fit and ``against`` by name
            (:func:`bayes_rheo.batch.lodo.exact_lodo`, ``compare --refit --exact-lodo``):
            they replace PSIS-LOO at the dataset level.
        moment_match : bool
            Over rings, moment-match the PSIS-LOO of every ring with Pareto k above
            ArviZ's threshold (0.7 from 2150 draws on) in each fit of at least 400
            draws (:func:`bayes_rheo.inference.moment_match.ring_loo`: the model is
            compiled again from the compile cache, no refit; seconds a fit) before the
            comparison is read.

        Raises
        ------
        ValueError
            Where a fit of ``against`` is named as this result is, or is not of its data.
        """
        from bayes_rheo.analysis.reports import report

        if against is None:
            others = {}
        elif isinstance(against, Mapping):
            others = {k: _results.StoredResult.of(v).tree for k, v in against.items()}
        else:
            others = _results.load_rivals(against, self)
        name = self.tree.attrs.get("model_name", "result")
        if name in others:
            raise ValueError(f"compare: a fit of against is named {name!r}, as this result is")
        rings = None
        if others and moment_match:
            from bayes_rheo.inference.moment_match import ring_loos

            rings = ring_loos({name: self.tree, **others})
        return report(
            self, others or None, datasets=self.datasets, force=force, lodo=lodo, rings=rings
        )

    def design(
        self,
        candidates: PathLike | Sequence,
        target: Sequence[str] = ("b",),
        *,
        draws: int = 100,
        seed: int = 0,
    ) -> DesignReport:
        """Which run next: candidate runs ranked by what they would tell of ``target``.

        ``candidates`` is a candidates file (``models/candidates.toml``'s format) or
        its :class:`~bayes_rheo.io.candidates.Candidate` list.
        """
        from bayes_rheo.analysis.reports import design_report
        from bayes_rheo.io.candidates import load_candidates

        if isinstance(candidates, str | Path):
            candidates = load_candidates(candidates)
        return design_report(self.tree, candidates, tuple(target), draws=draws, seed=seed)

    def discriminate(
        self,
        candidates: PathLike | Sequence,
        against: PathLike | xr.DataTree | _results.StoredResult,
        *,
        draws: int = 100,
        seed: int = 0,
    ) -> DiscriminationReport:
        """Which run tells this fit's rheology from a rival's (``design --against``).

        Candidate runs ranked by the expected difference in the run's log predictive
        density between the two models, data simulated from each in turn
        (:mod:`bayes_rheo.analysis.discriminate`).

        Parameters
        ----------
        candidates : path or sequence of Candidate
            A candidates file (``models/candidates.toml``'s format) or its list.
        against : path, DataTree or StoredResult
            The rival: a fit of another spec to the same data (e.g. the local rheology's,
            ``{stem}.local{suffix}`` beside a result after ``compare --refit``).
        draws : int
            Posterior draws per model.
        seed : int
            Which draws, and the simulated noise.

        Raises
        ------
        bayes_rheo.errors.InputError
            If the rival is not a fit of the same data.
        """
        from bayes_rheo.analysis.reports import discrimination_report
        from bayes_rheo.io.candidates import load_candidates

        if isinstance(candidates, str | Path):
            candidates = load_candidates(candidates)
        rival: _results.StoredResult = (
            load(against) if isinstance(against, str | Path) else _results.StoredResult.of(against)
        )
        return discrimination_report(self, rival, candidates, draws=draws, seed=seed)

    def figures(
        self, names: Sequence[str] | None = None, *, draws: int = 200
    ) -> dict[str, Figure]:
        """Draw the fit's figures by name (default: all it supports), from ``draws`` solves."""
        from bayes_rheo import plots

        return plots.figures(self.tree, self.datasets, n_draws=draws, names=names)

    def plot(self, name: str, *, draws: int = 200) -> Figure:
        """Draw one figure (a name of :data:`bayes_rheo.plots.FIGURES`, e.g. ``"speed"``)."""
        return self.figures([name], draws=draws)[name]

    def save(self, path: PathLike) -> Path:
        """Write the fit to ``path`` (netCDF, or Zarr for a ``.zarr`` path), atomically."""
        return _results.save(self.tree, path)

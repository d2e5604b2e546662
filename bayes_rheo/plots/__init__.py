"""Figures of a fit: one function per figure, each returning a matplotlib Figure.

The figures follow the paper's: v(r) on a log axis with posterior predictive bands
(Fig. 6b, fig:bestfit), mu(I) against the local law (Fig. 6a), gammadot(r) (Fig. 3b,
fig:spd), xi^2(mu) measured from the kinematics against Eq. 7 (Fig. 7b, fig:xi) and
F(phi) (Fig. 8, fig:fdv); and the posterior's own: a forest of mu_s, A, b by particle
type grouped by material and shape, the mu_s-A correlation, prior against posterior.

Bands are central intervals of the posterior draws (the darker 50%, the lighter 94%);
the forest's intervals are HDIs, as in ``bayes-rheo summary``.
Distances are from the inner wall in grain diameters. Posterior fields come from
:func:`bayes_rheo.analysis.derived.posterior_fields`; pass them in (``fields=``) to draw several
figures from one set of forward solves, as :func:`figures` does.

The figures along the cell and the data's speed profiles (:mod:`.profiles`), the
rheology's laws against the kinematics (:mod:`.rheology`), the posterior's parameters
(:mod:`.parameters`), the design figure of candidate runs (:mod:`.candidates`); here
the registry :data:`FIGURES`, :func:`figures` and the writers :func:`save_figure` and
:func:`save_figures`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import xarray as xr

from bayes_rheo.errors import OptionError
from bayes_rheo.io._atomic import atomic_path
from bayes_rheo.io.datasets import Dataset
from bayes_rheo.io.results import StoredResult
from bayes_rheo.plots._common import _fields
from bayes_rheo.plots.candidates import design
from bayes_rheo.plots.parameters import forest, pair, prior_posterior
from bayes_rheo.plots.profiles import shear_rate, speed, speed_profiles
from bayes_rheo.plots.rheology import cooperative_length, flow_curve, fluidity_function

#: Figure name -> what it shows; the names of :func:`figures` and ``bayes-rheo plot``.
FIGURES = {
    "speed": "v(r), log axis, posterior predictive bands (Fig. 6b)",
    "flow_curve": "mu(I) with the local law and posterior bands (Fig. 6a)",
    "shear_rate": "gammadot(r): posterior, Fourier derivative, Eq. 10 (Fig. 3b)",
    "forest": "mu_s, A, b by particle type, grouped by material and shape",
    "pair": "joint posterior of mu_s and A",
    "cooperative_length": "xi^2(mu), kinematic against Eq. 7 (Fig. 7b)",
    "fluidity_function": "F(phi) = g d / delta_v (Fig. 8)",
    "prior_posterior": "prior against posterior of mu_s, A, b",
}


#: Figures that need the cooperative amplitude A (not drawn for a local-rheology fit).
NEEDS_A = {"pair", "cooperative_length"}
#: Figures of the cooperative model's own laws (not drawn for a gradient-rheology fit).
COOPERATIVE_ONLY = {"cooperative_length"}


def figures(
    dt: xr.DataTree,
    datasets: Sequence[Dataset],
    *,
    n_draws: int = 200,
    prior=None,
    names: Sequence[str] | None = None,
) -> dict[str, plt.Figure]:
    """Draw the figures of :data:`FIGURES` (or ``names``), sharing one set of forward solves.

    By default every figure the result supports: a local-rheology fit (no ``A``) has
    no :data:`NEEDS_A` figures, a gradient-rheology fit no :data:`COOPERATIVE_ONLY` ones,
    a result without a ``prior`` group no prior-posterior.

    Raises
    ------
    ValueError
        For a name not in :data:`FIGURES`.
    """
    has_A, has_prior = "A" in dt["posterior"], "prior" in dt.children
    gradient = StoredResult.of(dt).spec.rheology == "gradient"
    if names is None:
        names = [
            n
            for n in FIGURES
            if (has_A or n not in NEEDS_A)
            and (has_prior or n != "prior_posterior")
            and not (gradient and n in COOPERATIVE_ONLY)
        ]
    names = list(names)
    unknown = [n for n in names if n not in FIGURES]
    if unknown:
        raise OptionError(f"unknown figure {unknown[0]!r}; expected one of {', '.join(FIGURES)}")
    if not has_A and NEEDS_A & set(names):
        raise OptionError(
            f"figure {sorted(NEEDS_A & set(names))[0]!r} needs A, and this result "
            f"({dt.attrs.get('model_name', 'a local-rheology fit')}) has none"
        )
    if gradient and COOPERATIVE_ONLY & set(names):
        raise OptionError(
            f"figure {sorted(COOPERATIVE_ONLY & set(names))[0]!r} sets the cooperative model's "
            "Eq. 7 against the kinematics; this result fits the gradient rheology"
        )
    needs_fields = {"speed", "flow_curve", "shear_rate", "fluidity_function"}
    fields = _fields(dt, datasets, None, n_draws=n_draws) if needs_fields & set(names) else None
    make = {
        "speed": lambda: speed(dt, datasets, fields=fields),
        "flow_curve": lambda: flow_curve(dt, datasets, fields=fields),
        "shear_rate": lambda: shear_rate(dt, datasets, fields=fields),
        "forest": lambda: forest(dt, datasets),
        "pair": lambda: pair(dt),
        "cooperative_length": lambda: cooperative_length(dt, datasets),
        "fluidity_function": lambda: fluidity_function(dt, datasets, fields=fields),
        "prior_posterior": lambda: prior_posterior(dt, prior),
    }
    return {name: make[name]() for name in names}


def save_figure(fig, path: Path | str, *, close: bool = False, **kwargs) -> Path:
    """Write ``fig`` atomically (temporary file beside ``path``, then rename).

    ``close`` closes the figure once written (a batch of figures holds no memory).
    """
    path = Path(path)
    with atomic_path(path, suffix=path.suffix) as tmp:
        fig.savefig(tmp, **kwargs)
    if close:
        plt.close(fig)
    return path


def save_figures(
    figs: dict[str, plt.Figure], folder: Path | str, *, dpi: int, pdf: bool = False
) -> list[Path]:
    """Write each figure as ``folder/<name>.png`` (and ``.pdf``), then close it.

    Returns the paths written, in order.
    """
    paths = []
    for name, fig in figs.items():
        for suffix in (".png", ".pdf") if pdf else (".png",):
            paths.append(save_figure(fig, Path(folder) / f"{name}{suffix}", dpi=dpi))
        plt.close(fig)
    return paths


__all__ = [
    "FIGURES",
    "NEEDS_A",
    "cooperative_length",
    "design",
    "figures",
    "flow_curve",
    "fluidity_function",
    "forest",
    "pair",
    "prior_posterior",
    "save_figure",
    "save_figures",
    "shear_rate",
    "speed",
    "speed_profiles",
]

"""Figures of the posterior's parameters: the forest, the mu_s-A pair, prior and posterior.

The forest's intervals are HDIs, as in ``bayes-rheo summary``.
"""

from __future__ import annotations

from collections.abc import Sequence

import arviz as az
import matplotlib.pyplot as plt
import numpy as np
import xarray as xr

from bayes_rheo.errors import OptionError
from bayes_rheo.io.datasets import Dataset
from bayes_rheo.io.spec import PARAMETERS
from bayes_rheo.plots._common import (
    BANDS,
    _draws,
    _particle_order,
    _plain_log_axis,
    _posterior,
    _shape_colour,
)

LABELS = {"mu_s": r"$\mu_s$", "A": r"$A$", "b": r"$b$"}
MATERIAL_MARKERS = ("o", "s", "^", "D", "v", "P")


def forest(dt: xr.DataTree, datasets: Sequence[Dataset] | None = None):
    """mu_s, A, b of every particle type, 50% and 94% HDIs, grouped by material.

    Colour is the shape composition (mixtures mix the colours), marker the material.
    With synthetic ``datasets``, the generating values are marked with a red cross.
    """
    post = _posterior(dt)
    from bayes_rheo.analysis.compare import particle_info

    info = particle_info(dt)
    particles = _particle_order(dt)
    materials = sorted({info[p].material for p in particles})
    present = [n for n in PARAMETERS if n in post]  # a local-rheology fit has no A
    fig, axes = plt.subplots(
        1,
        len(present),
        figsize=(3.7 * len(present), 0.45 * len(particles) + 1.6),
        sharey=True,
        layout="constrained",
        squeeze=False,
    )
    axes = axes[0]
    y = np.arange(len(particles))[::-1]
    truths = {ds.particle: ds.truth for ds in datasets or () if ds.synthetic}
    for ax, name in zip(axes, present, strict=True):
        for yi, p in zip(y, particles, strict=True):
            x = _draws(post, name, particle=p)
            colour = _shape_colour(info[p].shape)
            marker = MATERIAL_MARKERS[materials.index(info[p].material) % len(MATERIAL_MARKERS)]
            for prob, lw in zip(BANDS, (1.2, 3.5), strict=True):
                lo, hi = az.hdi(x, prob=prob)  # as bayes-rheo summary and compare report
                ax.plot([lo, hi], [yi, yi], color=colour, lw=lw, solid_capstyle="butt")
            ax.plot(np.median(x), yi, marker, color="k", mfc=colour, ms=6)
            truth = truths.get(p, {}).get(name)
            if truth is not None:
                ax.plot(truth, yi, "x", color="C3", ms=7, mew=1.5)
        for k in range(1, len(particles)):
            if info[particles[k]].material != info[particles[k - 1]].material:
                ax.axhline(y[k] + 0.5, color="0.7", lw=0.8)
        ax.set_title(LABELS[name])
        ax.grid(True, axis="x", alpha=0.3)
        if name == "b":
            ax.set_xscale("log")
            _plain_log_axis(ax.xaxis)

    def label(p):
        mix = " + ".join(f"{w:g} {s}" for s, w in info[p].shape.items())
        return f"{p}\n{info[p].material}: {mix}"

    axes[0].set_yticks(y, [label(p) for p in particles], fontsize=7)
    title = f"Posterior by particle type (median, {BANDS[1]:.0%} and {BANDS[0]:.0%} HDI)"
    fig.suptitle(title + (", generating values x" if truths else ""))
    return fig


def pair(dt: xr.DataTree, *, max_draws: int = 500):
    """Plot the joint posterior of mu_s and A of every particle type, with its correlation.

    In the creeping regime the data constrain the decay length ``A d / sqrt(mu_s - mu)``
    of the speed profile rather than mu_s and A separately: a higher mu_s goes with a
    larger A. The correlation printed in the legend is of the posterior draws.
    """
    post = _posterior(dt)
    from bayes_rheo.analysis.compare import particle_info

    info = particle_info(dt)
    rng = np.random.default_rng(0)
    fig, ax = plt.subplots(figsize=(6.5, 5.0), layout="constrained")
    for p in _particle_order(dt):
        mu_s, A = _draws(post, "mu_s", particle=p), _draws(post, "A", particle=p)
        pick = rng.choice(mu_s.size, size=min(max_draws, mu_s.size), replace=False)
        rho = np.corrcoef(mu_s, A)[0, 1]
        ax.scatter(
            mu_s[pick],
            A[pick],
            s=4,
            alpha=0.35,
            color=_shape_colour(info[p].shape),
            label=f"{p}  (corr {rho:+.2f})",
        )
    ax.set_xlabel(LABELS["mu_s"])
    ax.set_ylabel(LABELS["A"])
    ax.set_yscale("log")
    _plain_log_axis(ax.yaxis)
    ax.legend(fontsize=7, markerscale=3)
    ax.set_title(r"Joint posterior of $\mu_s$ and $A$")
    return fig


def prior_posterior(dt: xr.DataTree, prior: xr.Dataset | None = None):
    """Prior (grey) against posterior (one curve per particle type) of mu_s, A and b.

    A posterior as wide as its prior says the data did not inform the parameter:
    b in the creeping regime, where the local law is reached only at the inner wall.
    The prior is the fit's ``prior`` group (drawn from the model at fit time) unless
    ``prior`` is given.
    """
    post = _posterior(dt)
    if prior is None:
        if "prior" not in dt.children:
            raise OptionError(
                "this result has no prior group (it was fitted by an earlier bayes_rheo); "
                "refit it to draw the prior-posterior figure"
            )
        prior = dt["prior"].to_dataset()
    from bayes_rheo.analysis.compare import particle_info

    info = particle_info(dt)
    names = [n for n in PARAMETERS if n in post]
    fig, axes = plt.subplots(1, len(names), figsize=(4.0 * len(names), 3.4), layout="constrained")
    for ax, name in zip(np.atleast_1d(axes), names, strict=True):
        # densities per unit log(x), so the log axis shows their true shapes
        pr = np.log(prior[name].to_numpy().ravel())
        lo, hi = np.quantile(pr, [0.005, 0.995])
        dens, edges = np.histogram(pr, bins=np.linspace(lo, hi, 60), density=True)
        ax.stairs(dens, np.exp(edges), fill=True, color="0.82", label="prior (one type)")
        for p in _particle_order(dt):
            x = np.log(_draws(post, name, particle=p))
            dens, edges = np.histogram(x, bins=60, density=True)
            ax.stairs(dens, np.exp(edges), color=_shape_colour(info[p].shape), lw=1.1, label=p)
        ax.set_xscale("log")
        _plain_log_axis(ax.xaxis)
        ax.set_title(LABELS[name])
        ax.set_yticks([])
    np.atleast_1d(axes)[-1].legend(fontsize=6)
    fig.suptitle("Prior against posterior (log axis)")
    return fig

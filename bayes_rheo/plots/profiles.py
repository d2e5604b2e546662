"""Figures along the cell: the measured speed, and the model's v(r) and gammadot(r).

Distances are from the inner wall in grain diameters.
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np
import xarray as xr

from bayes_rheo.analysis import kinematics as km
from bayes_rheo.io.datasets import Dataset
from bayes_rheo.plots._common import (
    BANDS,
    _band,
    _dataset_colour,
    _fields,
    _grid,
    _note,
    _reason,
)


def _x(ds: Dataset, r) -> np.ndarray:
    return (np.asarray(r) - ds.R_i) / ds.d


def _log_errorbar(ax, x, v, se, **kwargs):
    """Points with log-normal error bars ``v exp(+-se/v)`` (never below zero)."""
    s = se / v
    ax.errorbar(x, v, yerr=[v * (1 - np.exp(-s)), v * (np.exp(s) - 1)], **kwargs)


def _eq10_line(ax, ds: Dataset, quantity: str) -> None:
    """Draw the Eq. 10 fit's ``v`` or ``gammadot`` over the rings it was fitted to."""
    try:
        fit = km.fit_speed(ds)
    except (ValueError, RuntimeError) as exc:
        _note(ax, f"no Eq. 10 fit: {_reason(exc)}", 0.9)
        return
    r = np.linspace(fit.r_min, fit.r_max, 200)
    ax.plot(_x(ds, r), getattr(fit, quantity)(r), "-.", color="0.2", lw=1, label="Eq. 10 fit")


def speed_profiles(datasets, *, floor=None):
    """Plot the measured v(r) of every dataset on one log axis (data only).

    Parameters
    ----------
    datasets : list of Dataset
        Datasets to draw.
    floor : float, optional
        Tracking floor [m/s] to mark; default: taken from the datasets' truth if present.

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig, ax = plt.subplots(figsize=(7.5, 5.0), layout="constrained")
    for ds in datasets:
        ax.errorbar(_x(ds, ds.r), ds.v, yerr=ds.v_se, fmt="o-", ms=3, lw=0.8, label=ds.name)
        if floor is None:
            floor = ds.truth.get("v_floor")
    if floor:
        ax.axhline(floor, color="0.4", ls=":", lw=1)
        ax.annotate("tracking floor", (ax.get_xlim()[1], floor), ha="right", va="bottom")
    ax.set_yscale("log")
    ax.set_xlabel("(r - R_i) / d")
    ax.set_ylabel("v [m/s]")
    title = "synthetic datasets" if all(ds.synthetic for ds in datasets) else "datasets"
    ax.set_title(f"Tangential speed of the {title}")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(True, which="major", alpha=0.3)
    return fig


def speed(dt: xr.DataTree, datasets: Sequence[Dataset], *, fields=None):
    """v(r) per dataset, log axis: data, the model's v (median, 50/94%) and the predictive.

    The grey band is the posterior predictive of the measured speed (tracking floor and
    noise included): the data should fall inside it. The coloured band is the model's
    speed itself, which keeps falling below the floor. The dash-dotted line is the
    Eq. 10 fit, on the rings it was fitted to.
    """
    fields = _fields(dt, datasets, fields)
    fig, axes = _grid(len(datasets))
    for ax, ds in zip(axes, datasets, strict=True):
        f = fields[ds.name]
        colour = _dataset_colour(ds)
        pred = f["v_pred"].to_numpy()
        lo, hi = np.quantile(pred, [(1 - BANDS[0]) / 2, (1 + BANDS[0]) / 2], axis=0)
        ax.vlines(
            _x(ds, ds.r),
            lo,
            hi,
            color="0.6",
            lw=3.5,
            alpha=0.6,
            label=f"predictive {BANDS[0]:.0%}",
        )
        _band(ax, _x(ds, f["radius"]), f["v"].to_numpy(), colour, label="model v(r)", log=True)
        _log_errorbar(ax, _x(ds, ds.r), ds.v, ds.v_se, fmt="o", ms=2.5, color="k", lw=0.6)
        _eq10_line(ax, ds, "v")
        ax.set_yscale("log")
        ax.set_ylim(max(np.nanmin(ds.v) / 30, 1e-12), np.nanmax(ds.v) * 3)
        ax.set_title(ds.name, fontsize=9)
        ax.set_xlabel("(r - R_i) / d")
        ax.set_ylabel("v [m/s]")
    axes[0].legend(fontsize=7, loc="upper right")
    fig.suptitle("Tangential speed: data, posterior of the model, posterior predictive")
    return fig


def shear_rate(dt: xr.DataTree, datasets: Sequence[Dataset], *, fields=None):
    """gammadot(r) per dataset: posterior bands, the Fourier derivative of the data, Eq. 10."""
    fields = _fields(dt, datasets, fields)
    fig, axes = _grid(len(datasets))
    for ax, ds in zip(axes, datasets, strict=True):
        f = fields[ds.name]
        colour = _dataset_colour(ds)
        _band(ax, _x(ds, f["radius"]), f["gammadot"].to_numpy(), colour, label="model", log=True)
        try:
            gd = km.fourier_shear_rate(ds)
        except ValueError as exc:
            _note(ax, f"no Fourier derivative: {_reason(exc)}", 0.5)
            gd = np.full(ds.r.size, np.nan)
        ax.plot(_x(ds, ds.r), gd, "o", ms=3, color="k", label="Fourier derivative")
        _eq10_line(ax, ds, "gammadot")
        ok = gd[np.isfinite(gd)]
        if ok.size:
            ax.set_ylim(ok.min() / 30, ok.max() * 5)
        ax.set_yscale("log")
        ax.set_title(ds.name, fontsize=9)
        ax.set_xlabel("(r - R_i) / d")
        ax.set_ylabel(r"$\dot\gamma$ [1/s]")
    axes[0].legend(fontsize=7)
    fig.suptitle("Shear rate (rings below 3 standard errors of speed left out)")
    return fig

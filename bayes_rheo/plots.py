"""Figures (matplotlib, non-interactive backend)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402


def speed_profiles(datasets, *, floor=None):
    """Plot v(r) of every dataset on a log axis, distance from the inner wall in d.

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
        x = (ds.r - ds.R_i) / ds.d
        ax.errorbar(x, ds.v, yerr=ds.v_se, fmt="o-", ms=3, lw=0.8, capsize=0, label=ds.name)
        if floor is None:
            floor = ds.truth.get("v_floor")
    if floor:
        ax.axhline(floor, color="0.4", ls=":", lw=1)
        ax.annotate("tracking floor", (ax.get_xlim()[1], floor), ha="right", va="bottom")
    ax.set_yscale("log")
    ax.set_xlabel("(r - R_i) / d")
    ax.set_ylabel("v [m/s]")
    ax.set_title("Bundled synthetic datasets: tangential speed")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(True, which="major", alpha=0.3)
    return fig


__all__ = ["speed_profiles"]

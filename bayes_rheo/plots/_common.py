"""What the figures share: posterior bands, panel grids, draws, colours, log axes, notes.

Bands are central intervals of the posterior draws (the darker 50%, the lighter 94%).
Colour is a particle type's shape composition (mixtures mix the colours).
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import xarray as xr

from bayes_rheo.io.datasets import Dataset

BANDS = (0.94, 0.5)
SHAPE_COLOURS = {"circle": "C0", "ellipse": "C1", "pentagon": "C2"}


def _band(ax, x, draws, colour, *, label=None, log=False):
    """Median line and central 50%/94% bands of ``draws`` (sample, x)."""
    draws = np.asarray(draws, float)
    if log:
        with np.errstate(divide="ignore", invalid="ignore"):
            y = np.log(np.where(draws > 0, draws, np.nan))
    else:
        y = draws
    # columns with no positive draw (v = 0 at the fixed outer wall) are left blank
    some = np.isfinite(y).any(axis=0)
    y = np.where(some, y, 0.0)
    for prob, alpha in zip(BANDS, (0.18, 0.35), strict=True):
        lo, hi = np.nanquantile(y, [(1 - prob) / 2, (1 + prob) / 2], axis=0)
        if log:
            lo, hi = np.exp(lo), np.exp(hi)
        ax.fill_between(
            x,
            np.where(some, lo, np.nan),
            np.where(some, hi, np.nan),
            color=colour,
            alpha=alpha,
            lw=0,
        )
    med = np.where(some, np.nanmedian(y, axis=0), np.nan)
    ax.plot(x, np.exp(med) if log else med, color=colour, lw=1.2, label=label)


def _grid(n: int, *, ncols: int = 4, size=(3.3, 2.7), sharex=False, sharey=False):
    ncols = min(ncols, n)
    nrows = -(-n // ncols)
    fig, axes = plt.subplots(
        nrows,
        ncols,
        figsize=(size[0] * ncols, size[1] * nrows),
        layout="constrained",
        squeeze=False,
        sharex=sharex,
        sharey=sharey,
    )
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:n])


def _fields(dt, datasets, fields, n_draws=200):
    if fields is None:
        from bayes_rheo.analysis.derived import posterior_fields

        fields = posterior_fields(dt, datasets, n_draws=n_draws)
    return fields


def _posterior(dt: xr.DataTree) -> xr.Dataset:
    return dt["posterior"].to_dataset()


def _draws(post: xr.Dataset, name: str, **sel) -> np.ndarray:
    return post[name].sel(**sel).to_numpy().ravel()


def _particle_order(dt) -> list[str]:
    """Particle types sorted by material, then by main shape."""
    from bayes_rheo.analysis.compare import particle_info

    info = particle_info(dt)
    names = [str(p) for p in _posterior(dt)["particle"].to_numpy()]
    return sorted(names, key=lambda p: (info[p].material, _main_shape(info[p].shape), p))


def _main_shape(shape: dict[str, float]) -> str:
    return max(shape, key=shape.get)


def _shape_colour(shape: dict[str, float]):
    """Colour of a shape composition: the mixture of its shapes' colours."""
    from matplotlib.colors import to_rgb

    rgb = sum(w * np.array(to_rgb(SHAPE_COLOURS.get(s, "0.4"))) for s, w in shape.items())
    return tuple(np.clip(rgb, 0, 1))


def _dataset_colour(ds: Dataset):
    return _shape_colour(ds.shape)


def _plain_log_axis(axis):
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(ScalarFormatter())
    axis.set_minor_formatter(NullFormatter())


def _reason(exc: Exception) -> str:
    """Return a data error's message without its file path (the panel names the dataset)."""
    return str(exc).split(": ", 1)[-1]


def _note(ax, text: str, y: float = 0.02) -> None:
    """Say in the panel what could not be drawn, rather than leave it out silently."""
    ax.text(0.98, y, text, transform=ax.transAxes, ha="right", va="bottom", fontsize=5, wrap=True)

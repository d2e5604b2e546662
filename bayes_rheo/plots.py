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
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import arviz as az
import matplotlib.pyplot as plt
import numpy as np
import xarray as xr

from bayes_rheo.analysis import kinematics as km
from bayes_rheo.errors import OptionError
from bayes_rheo.forward import physics as ph
from bayes_rheo.io._atomic import atomic_path
from bayes_rheo.io.datasets import Dataset
from bayes_rheo.io.spec import PARAMETERS

LABELS = {"mu_s": r"$\mu_s$", "A": r"$A$", "b": r"$b$"}
BANDS = (0.94, 0.5)
SHAPE_COLOURS = {"circle": "C0", "ellipse": "C1", "pentagon": "C2"}
MATERIAL_MARKERS = ("o", "s", "^", "D", "v", "P")
DATASET_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "h")


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


def _x(ds: Dataset, r) -> np.ndarray:
    return (np.asarray(r) - ds.R_i) / ds.d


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


def _log_errorbar(ax, x, v, se, **kwargs):
    """Points with log-normal error bars ``v exp(+-se/v)`` (never below zero)."""
    s = se / v
    ax.errorbar(x, v, yerr=[v * (1 - np.exp(-s)), v * (np.exp(s) - 1)], **kwargs)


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


def _eq10_line(ax, ds: Dataset, quantity: str) -> None:
    """Draw the Eq. 10 fit's ``v`` or ``gammadot`` over the rings it was fitted to."""
    try:
        fit = km.fit_speed(ds)
    except (ValueError, RuntimeError) as exc:
        _note(ax, f"no Eq. 10 fit: {_reason(exc)}", 0.9)
        return
    r = np.linspace(fit.r_min, fit.r_max, 200)
    ax.plot(_x(ds, r), getattr(fit, quantity)(r), "-.", color="0.2", lw=1, label="Eq. 10 fit")


def _resolved_extent(ds: Dataset) -> float:
    """Radius of the last resolved ring of the run from the inner wall [m]."""
    return float(ds.r[max(km.resolved_run(ds) - 1, 0)])


# --------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------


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


def flow_curve(dt: xr.DataTree, datasets: Sequence[Dataset], *, fields=None):
    """mu(I) per particle type: the model's curves, the local law and the kinematic points.

    Solid: the model's (I(r), mu(r)) along the cell (posterior median of mu at each
    radius against the median I), one per dataset. Dashed with a band: the local law
    ``mu = mu_s + b I`` (Eq. 4) of the posterior. Points: ``I`` from the Fourier shear
    rate and ``mu`` from the wall stresses (model-free). Where the points sit below the
    local law the flow is nonlocal: the creeping regime, ``mu < mu_s`` at finite ``I``.
    """
    fields = _fields(dt, datasets, fields)
    post = _posterior(dt)
    particles = _particle_order(dt)
    fig, axes = _grid(len(particles), ncols=3, size=(3.8, 3.0))
    I_grid = np.logspace(-9, -1, 200)
    for ax, particle in zip(axes, particles, strict=True):
        mu_s = _draws(post, "mu_s", particle=particle)
        b = _draws(post, "b", particle=particle)
        law = mu_s[:, None] + b[:, None] * I_grid[None, :]
        _band(ax, I_grid, law[:: max(1, law.shape[0] // 400)], "0.3", label="local law")
        ax.lines[-1].set_linestyle("--")
        top = np.quantile(mu_s, 0.97)
        own = [ds for ds in datasets if ds.particle == particle]
        for j, ds in enumerate(own):
            f = fields[ds.name]
            colour = _dataset_colour(ds)
            # from the first ring to the last resolved one: where the data say something
            r = f["radius"].to_numpy()
            inside = (r >= ds.r[0]) & (r <= _resolved_extent(ds))
            if not inside.any():
                continue
            I_med = np.median(f["I"].to_numpy()[:, inside], axis=0)
            mu_med = np.median(f["mu"].to_numpy()[:, inside], axis=0)
            style = ("-", "--", ":")[j % 3]
            ax.plot(I_med, mu_med, style, color=colour, lw=1.4, label=f"model {ds.name}")
            top = max(top, mu_med.max())
            try:
                st = km.fit_stress(ds)
                T = ph.microscopic_time(ds.d, ds.rho, st.P)
                I_kin = km.fourier_shear_rate(ds) * T
                marker = ("o", "s", "^")[j % 3]
                ax.plot(I_kin, st.mu(ds.r), marker, ms=3, mfc="none", color=colour)
            except (ValueError, RuntimeError) as exc:
                _note(ax, f"{ds.name}: no kinematic points ({_reason(exc)})", 0.02 + 0.05 * j)
        ax.set_xscale("log")
        ax.set_xlim(1e-8, 1e-1)
        ax.set_ylim(0.05, 1.25 * top)
        ax.set_title(particle, fontsize=9)
        ax.set_xlabel("I")
        ax.set_ylabel(r"$\mu$")
        ax.legend(fontsize=6, loc="upper left")
    fig.suptitle(r"$\mu(I)$: model along the cell, local law (Eq. 4), kinematic points")
    return fig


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


def cooperative_length(dt: xr.DataTree, datasets: Sequence[Dataset]):
    """xi^2(mu) / d^2 per dataset: kinematic (Eq. 6 solved for xi^2) against Eq. 7.

    Dash-dotted: the kinematic measurement from the Eq. 10 fit and the wall stresses.
    Band: Eq. 7, ``(A d)^2 / |mu - mu_s|``, over the posterior of mu_s and A (``(A d)^2
    / |mu - mu_s|^(2 nu)`` over nu's too, where the fit has the exponent free). Vertical
    lines: mu_s from the divergence of the kinematic xi^2 (grey band: its bootstrap
    standard error), the posterior median of mu_s, and the slow-run value.
    """
    post = _posterior(dt)
    fig, axes = _grid(len(datasets))
    for ax, ds in zip(axes, datasets, strict=True):
        colour = _dataset_colour(ds)
        mu_s = _draws(post, "mu_s", particle=ds.particle)
        A = _draws(post, "A", particle=ds.particle)
        nu = _draws(post, "nu", particle=ds.particle) if "nu" in post else np.full_like(A, 0.5)
        try:
            kin = km.kinematic_length(ds)
        except (ValueError, RuntimeError) as exc:
            _note(ax, f"no kinematic xi: {_reason(exc)}", 0.5)
            continue
        mu = np.linspace(kin.mu.min(), max(kin.mu.max(), np.quantile(mu_s, 0.97)) * 1.05, 300)
        step = max(1, mu_s.size // 400)
        excess = np.abs(mu[None, :] - mu_s[::step, None])
        theory = A[::step, None] ** 2 / excess ** (2.0 * nu[::step, None])
        _band(ax, mu, theory, colour, label="Eq. 7 (posterior)", log=True)
        # xi^2 <= 0 (the flowing side, unresolved) is a gap in the line, not a jump
        xi2 = np.where(kin.xi2 > 0, kin.xi2, np.nan) / ds.d**2
        ax.plot(kin.mu, xi2, "-.", color="k", lw=1.2, label="kinematic")
        est = km.divergence_estimate(ds, n=100)
        if np.isfinite(est["mu_s"]):
            if np.isfinite(est["mu_s_sd"]):
                lo, hi = est["mu_s"] - est["mu_s_sd"], est["mu_s"] + est["mu_s_sd"]
                ax.axvspan(lo, hi, color="0.8")
            ax.axvline(est["mu_s"], color="k", lw=0.8, ls="-.", label="kinematic mu_s")
        ax.axvline(np.median(mu_s), color=colour, lw=1, label="posterior mu_s")
        if ds.slow_mu_s is not None:
            ax.axvline(ds.slow_mu_s, color="0.3", lw=0.8, ls=":", label="slow run")
        ax.set_yscale("log")
        ax.set_ylim(0.05, 500)
        ax.set_title(ds.name, fontsize=9)
        ax.set_xlabel(r"$\mu$")
        ax.set_ylabel(r"$\xi^2 / d^2$")
    axes[0].legend(fontsize=7, loc="upper left")
    fig.suptitle(r"Cooperative length: kinematic $\xi^2(\mu)$ against Eq. 7")
    return fig


def fluidity_function(dt: xr.DataTree, datasets: Sequence[Dataset], *, fields=None):
    """F(phi) = g d / delta_v (Eq. 11): from the kinematics and from the posterior g.

    Filled points: ``g`` from the Fourier shear rate and the wall stresses. Open
    points: ``g`` of the posterior (median at each ring). Both use the measured
    velocity fluctuation ``delta_v``.
    """
    fields = _fields(dt, datasets, fields)
    fig, ax = plt.subplots(figsize=(7.0, 5.0), layout="constrained")
    skipped = []
    for j, ds in enumerate(datasets):
        colour = _dataset_colour(ds)
        marker = DATASET_MARKERS[j % len(DATASET_MARKERS)]
        try:
            F = km.fluidity_function(ds)
        except (ValueError, RuntimeError) as exc:
            skipped.append(f"{ds.name}: {_reason(exc)}")
            continue
        ax.errorbar(
            F["phi"], F["F"], yerr=F["F_se"], fmt=marker, ms=3.5, color=colour, lw=0.6,
            label=ds.name,
        )  # fmt: skip
        f = fields[ds.name]
        g_post = np.median(f["g"].to_numpy(), axis=0)
        at = np.isin(ds.r, F["r"])
        g_rings = np.interp(ds.r[at], f["radius"].to_numpy(), g_post)
        dv = ds.profiles["dv"].to_numpy(float)[at]
        phi = ds.profiles["phi"].to_numpy(float)[at]
        ax.plot(phi, g_rings * ds.d / dv, marker, ms=4, mfc="none", color=colour)
    for k, note in enumerate(skipped):
        ax.text(0.01, 0.01 + 0.04 * k, f"not drawn: {note}", transform=ax.transAxes, fontsize=6)
    ax.set_ylim(0, None)
    ax.set_xlabel(r"$\phi$")
    ax.set_ylabel(r"$F(\phi) = g\,d / \delta v$")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(r"$F(\phi)$, Eq. 11: kinematic (filled) and posterior $g$ (open)")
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
    no :data:`NEEDS_A` figures, a result without a ``prior`` group no prior-posterior.

    Raises
    ------
    ValueError
        For a name not in :data:`FIGURES`.
    """
    has_A, has_prior = "A" in dt["posterior"], "prior" in dt.children
    if names is None:
        names = [
            n
            for n in FIGURES
            if (has_A or n not in NEEDS_A) and (has_prior or n != "prior_posterior")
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
    "cooperative_length",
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


def design(rows: list[dict], target: str = "b"):
    """Predicted posterior sd of log ``target`` against wall speed, one line per pressure.

    ``rows`` from :func:`bayes_rheo.analysis.design.design`; candidates of one particle
    type and cell make a line per pressure (others are points); today's sd is the dashed
    line, and a filled marker says the wall yields at its local fluidity in most draws.
    """
    fig, ax = plt.subplots(figsize=(5.2, 3.6), constrained_layout=True)
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r[f"sd_predicted_{target}"] is not None:
            groups.setdefault((r["particle"], r["cell"], r["P"]), []).append(r)
    colours = plt.cm.viridis(np.linspace(0.1, 0.85, max(len(groups), 1)))
    for (particle, cell, P), colour in zip(sorted(groups), colours, strict=True):
        g = sorted(groups[(particle, cell, P)], key=lambda r: r["wall_speed_over_d"])
        x = [r["wall_speed_over_d"] for r in g]
        y = [r[f"sd_predicted_{target}"] for r in g]
        style = "-" if len(g) > 1 else ""
        ax.plot(x, y, style, color=colour, label=f"{particle}, {P / 1000:g} kPa")
        for xi, yi, r in zip(x, y, g, strict=True):
            filled = (r["local_fraction"] or 0) > 0.5
            ax.plot(xi, yi, "o", color=colour, mfc=colour if filled else "white", ms=4)
    for k, x in enumerate(sorted({r["cell_wall_speed_over_d"] for r in rows})):
        label = "the fitted runs' speed" if k == 0 else None
        ax.axvline(x, color="0.6", ls=":", lw=1, label=label)
    now = sorted({round(r[f"sd_now_{target}"], 6) for r in rows})
    for k, sd in enumerate(now):
        ax.axhline(sd, color="0.4", ls="--", lw=1, label="today's sd" if k == 0 else None)
    ax.set_xscale("log")
    _plain_log_axis(ax.xaxis)
    ax.set_xlabel("inner-wall speed U / d [1/s]")
    ax.set_ylabel(f"predicted posterior sd of log {target}")
    ax.set_ylim(bottom=0)
    ax.set_title(f"which run next: the information about {target}", fontsize=10)
    ax.legend(fontsize=7, frameon=False)
    return fig

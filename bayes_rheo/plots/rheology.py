"""Figures of the rheology's laws: the model's against those measured from the kinematics.

mu(I) against the local law (Eq. 4), xi^2(mu) against Eq. 7, and F(phi) (Eq. 11).
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np
import xarray as xr

from bayes_rheo.analysis import kinematics as km
from bayes_rheo.analysis import stress_fit
from bayes_rheo.forward import physics as ph
from bayes_rheo.io.datasets import Dataset
from bayes_rheo.plots._common import (
    _band,
    _dataset_colour,
    _draws,
    _fields,
    _grid,
    _note,
    _particle_order,
    _posterior,
    _reason,
)

DATASET_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "h")


def _resolved_extent(ds: Dataset) -> float:
    """Radius of the last resolved ring of the run from the inner wall [m]."""
    return float(ds.r[max(km.resolved_run(ds) - 1, 0)])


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
                st = stress_fit.fit_stress(ds)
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

"""Model-free analyses of a dataset, as in the paper (no posterior, no forward solve).

These are the measurements the cooperative model is checked against, computed from
the profiles and the boundary stresses alone:

- the shear rate by Fourier derivative of the ring speeds (``gammadot = |v' - v/r| / 2``);
- the empirical speed fit of Eq. 10 (eq:fit_speed);
- the kinematic cooperative length: the fluidity equation (Eq. 6, eq:k3) solved for
  ``xi^2 = (g - g_loc) / (g'' + g'/r)`` with ``g = gammadot / mu`` and its derivatives
  from the Eq. 10 fit, and ``mu_s`` located at the divergence of ``xi^2``;
- ``F(phi) = g d / delta_v`` (Eq. 11, eq:g_micro) at every ring.

The stress ratio ``mu(r) = tau(r) / P`` they divide by is fitted to the stresses and
the packing fraction in :mod:`.stress_fit`. Everything here is a point estimate with a
propagated standard error where one is cheap, else the spread over parametric
resamples (:mod:`.bootstrap`); the posterior of the Bayesian fit is the calibrated
version of the same quantities (:mod:`bayes_rheo.analysis.derived`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bayes_rheo.analysis.bootstrap import bootstrap
from bayes_rheo.analysis.stress_fit import StressFit, fit_stress
from bayes_rheo.forward import physics as ph
from bayes_rheo.io.datasets import Dataset, data_error
from bayes_rheo.problem.observation import shear_rate_from_speed

#: Rings used by the speed fit and the Fourier derivative: speed at least this many
#: standard errors (rings near the tracking floor carry no slope).
MIN_SNR = 3.0


def resolved(ds: Dataset, min_snr: float = MIN_SNR) -> np.ndarray:
    """Rings whose speed is at least ``min_snr`` standard errors (inside the cell)."""
    return (ds.v >= min_snr * ds.v_se) & (ds.r > ds.R_i) & (ds.r < ds.R_o)


def resolved_run(ds: Dataset, min_snr: float = MIN_SNR) -> int:
    """Count the resolved rings in one run from the inner wall.

    The first unresolved ring ends the run: beyond it the profile is floor-dominated.
    """
    keep = resolved(ds, min_snr)
    return int(np.argmin(keep)) if not keep.all() else keep.size


# --------------------------------------------------------------------------------------
# Shear rate by Fourier derivative
# --------------------------------------------------------------------------------------


def fourier_derivative(y: np.ndarray, h: float, smooth: float = 0.0) -> np.ndarray:
    """Differentiate samples ``y`` at uniform spacing ``h`` by a sine series.

    The line through the end points is removed, the rest (zero at both ends) is
    extended as an odd function, differentiated in Fourier space with an optional
    Gaussian low-pass of standard deviation ``smooth`` (same unit as ``h``), and the
    line's slope added back. A sine series does not ring at the ends the way a plain
    periodic FFT of a non-periodic profile does.
    """
    y = np.asarray(y, dtype=float)
    n = y.size
    if n < 3:
        raise ValueError(f"need at least 3 samples for a Fourier derivative, got {n}")
    slope = (y[-1] - y[0]) / ((n - 1) * h)
    rest = y - (y[0] + slope * h * np.arange(n))
    odd = np.concatenate([rest, -rest[-2:0:-1]])
    k = 2.0 * np.pi * np.fft.fftfreq(odd.size, d=h)
    spectrum = np.fft.fft(odd) * 1j * k * np.exp(-0.5 * (k * smooth) ** 2)
    return np.fft.ifft(spectrum).real[:n] + slope


def fourier_shear_rate(ds: Dataset, smooth: float | None = None, min_snr: float = MIN_SNR):
    """Shear rate at the rings, ``|dv/dr - v/r| / 2``, by Fourier derivative of ``log v``.

    ``log v`` is differentiated rather than ``v`` (it is smooth over the four decades
    the speed falls); ``dv/dr = v (log v)'``. Only the resolved rings (speed at least
    ``min_snr`` standard errors, one contiguous run from the inner wall) are used; the
    rest are NaN, as their slope is tracking noise. The two end rings of the run are
    NaN too: a derivative there depends on how the profile continues beyond the data.
    On the generating profiles of the bundled cells (no noise) the first ring, half a
    ring from the wall's boundary layer, came out 0.36-0.44 high in ``log gammadot``
    with this derivative and 0.19-0.21 high even with one-sided differences; the
    interior rings are within 0.004 (median).

    Parameters
    ----------
    ds : Dataset
        The dataset (rings of uniform width).
    smooth : float, optional
        Gaussian low-pass width [m]; default one ring spacing.
    min_snr : float
        Resolution threshold.

    Returns
    -------
    ndarray
        gammadot at every ring [1/s] (NaN where unresolved and at the run's end rings).

    Raises
    ------
    ValueError
        If the rings of the run are not evenly spaced (a Fourier derivative needs it).
    """
    r = ds.r
    last = resolved_run(ds, min_snr)
    out = np.full(r.size, np.nan)
    if last < 5:
        return out
    steps = np.diff(r[:last])
    h = float(np.median(steps))
    if np.max(np.abs(steps - h)) > 0.01 * h:
        i = int(np.argmax(np.abs(steps - h)))
        raise data_error(
            ds.path / "profiles.csv",
            "column r",
            f"rings at r = {r[i]:.6g} and {r[i + 1]:.6g} m are {steps[i]:.3g} m apart, the "
            f"others {h:.3g} m: the Fourier shear rate needs evenly spaced rings",
        )
    dlogv = fourier_derivative(np.log(ds.v[:last]), h, smooth=h if smooth is None else smooth)
    v = ds.v[:last]
    out[1 : last - 1] = shear_rate_from_speed(v * dlogv, v, r[:last])[1:-1]
    return out


# --------------------------------------------------------------------------------------
# Eq. 10 and the kinematic cooperative length
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SpeedFit:
    """The empirical profile ``v = v0 exp(a3 r^3 + a2 r^2 + a1 r + a0)`` (Eq. 10).

    ``v0`` is 1 m/s (it is redundant with ``a0``); ``r`` in metres.

    Attributes
    ----------
    a3, a2, a1, a0 : float
        Coefficients [1/m^3, 1/m^2, 1/m, -].
    r_min, r_max : float
        Radii of the first and last ring fitted [m].
    n_rings : int
        Rings fitted.
    chi2_dof : float
        Reduced chi-square of the fit in ``log v``.
    """

    a3: float
    a2: float
    a1: float
    a0: float
    r_min: float
    r_max: float
    n_rings: int
    chi2_dof: float

    def v(self, r) -> np.ndarray:
        """Speed [m/s]."""
        return ph.empirical_speed(r, v0=1.0, a3=self.a3, a2=self.a2, a1=self.a1, a0=self.a0)

    def dlogv(self, r) -> np.ndarray:
        """``d log v / dr`` [1/m]."""
        r = np.asarray(r, float)
        return (3 * self.a3 * r + 2 * self.a2) * r + self.a1

    def gammadot(self, r) -> np.ndarray:
        """Shear rate ``|dv/dr - v/r| / 2`` [1/s]."""
        r = np.asarray(r, float)
        return shear_rate_from_speed(self.v(r) * self.dlogv(r), self.v(r), r)


def fit_speed(ds: Dataset, *, r_max: float | None = None, min_snr: float = MIN_SNR) -> SpeedFit:
    """Weighted least-squares fit of Eq. 10 to ``log v`` at the resolved rings.

    Parameters
    ----------
    ds : Dataset
        The dataset.
    r_max : float, optional
        Fit rings with ``r <= r_max`` only [m] (default: every resolved ring of the
        contiguous run from the inner wall).
    min_snr : float
        Rings with a speed below ``min_snr`` standard errors are left out.
    """
    sel = np.zeros(ds.r.size, bool)
    sel[: resolved_run(ds, min_snr)] = True
    if r_max is not None:
        sel &= ds.r <= r_max
    if sel.sum() < 6:
        raise data_error(
            ds.path / "profiles.csv",
            "column v",
            f"only {int(sel.sum())} rings with v >= {min_snr} v_se from the inner wall; "
            "Eq. 10 needs at least 6",
        )
    # scaled radius keeps the cubic well conditioned; convert back to SI coefficients
    x = (ds.r[sel] - ds.R_i) / ds.d
    y = np.log(ds.v[sel])
    s = ds.v_se[sel] / ds.v[sel]
    c, cov = np.polyfit(x, y, 3, w=1.0 / s, cov="unscaled")
    resid = (y - np.polyval(c, x)) / s
    # p(x) with x = (r - R_i)/d  ->  coefficients in r
    poly_r = np.polynomial.Polynomial(c[::-1])(
        np.polynomial.Polynomial([-ds.R_i / ds.d, 1 / ds.d])
    )
    a0, a1, a2, a3 = poly_r.coef
    return SpeedFit(
        a3=float(a3),
        a2=float(a2),
        a1=float(a1),
        a0=float(a0),
        r_min=float(ds.r[sel].min()),
        r_max=float(ds.r[sel].max()),
        n_rings=int(sel.sum()),
        chi2_dof=float(np.sum(resid**2) / max(sel.sum() - 4, 1)),
    )


@dataclass(frozen=True)
class KinematicLength:
    """The cooperative length measured from the kinematics (Tang et al. 2018).

    Attributes
    ----------
    r : ndarray
        Radii where it is evaluated (inside the fitted rings) [m].
    mu : ndarray
        Stress ratio there (:class:`.stress_fit.StressFit`) [-].
    g : ndarray
        Fluidity ``gammadot / mu`` from the Eq. 10 fit [1/s].
    laplacian : ndarray
        ``g'' + g'/r`` [1/(s m^2)].
    g_loc : ndarray
        Local fluidity subtracted (zeros when no ``mu_s``, ``b`` were given) [1/s].
    xi2 : ndarray
        ``(g - g_loc) / (g'' + g'/r)`` [m^2]; it diverges where the Laplacian vanishes.
    d : float
        Grain diameter [m].
    """

    r: np.ndarray
    mu: np.ndarray
    g: np.ndarray
    laplacian: np.ndarray
    g_loc: np.ndarray
    xi2: np.ndarray
    d: float


def kinematic_length(
    ds: Dataset,
    speed: SpeedFit | None = None,
    stress: StressFit | None = None,
    *,
    mu_s: float | None = None,
    b: float | None = None,
    n: int = 2001,
) -> KinematicLength:
    """Solve the fluidity equation (Eq. 6) for ``xi^2`` using derivatives of the Eq. 10 fit.

    ``xi^2 = (g - g_loc) / (g'' + g'/r)``, ``g = gammadot / mu``. Without ``mu_s`` and
    ``b`` the local fluidity is left out: exact where ``mu < mu_s`` (``g_loc = 0``),
    the creeping region the measurement is made in, and the divergence (where the
    Laplacian vanishes) does not depend on it. Derivatives are taken on ``n`` points
    between the first and last fitted ring by second-order differences of the smooth fit.
    """
    speed = speed or fit_speed(ds)
    stress = stress or fit_stress(ds)
    r = np.linspace(speed.r_min, speed.r_max, n)
    mu = stress.mu(r)
    g = speed.gammadot(r) / mu
    dg = np.gradient(g, r, edge_order=2)
    lap = np.gradient(dg, r, edge_order=2) + dg / r
    if mu_s is not None and b is not None:
        T = ph.microscopic_time(ds.d, ds.rho, stress.P)
        g_loc = ph.local_fluidity(mu, mu_s=mu_s, b=b, T=T)
    else:
        g_loc = np.zeros_like(g)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi2 = (g - g_loc) / lap
    # the end points of second differences are first order: drop them
    cut = slice(2, -2)
    return KinematicLength(
        r=r[cut], mu=mu[cut], g=g[cut], laplacian=lap[cut], g_loc=g_loc[cut], xi2=xi2[cut], d=ds.d
    )


@dataclass(frozen=True)
class Divergence:
    """Where the kinematic ``xi^2(mu)`` diverges, and how fast.

    Attributes
    ----------
    mu_s : float
        Stress ratio at the divergence [-].
    A : float
        Nonlocal amplitude from the slope, ``d^2 / xi^2 = (mu_s - mu) / A^2`` [-].
    mu_min, mu_max : float
        Range of ``mu`` of the creeping branch the line was fitted to [-].
    """

    mu_s: float
    A: float
    mu_min: float
    mu_max: float


def mu_s_from_divergence(kin: KinematicLength) -> Divergence:
    """Locate ``mu_s`` at the divergence of the kinematic ``xi^2(mu)``.

    Eq. 7 says ``d^2 / xi^2 = (mu_s - mu) / A^2`` on the creeping side (``mu < mu_s``):
    a straight line in ``mu`` that reaches zero, and ``xi^2`` infinity, at ``mu_s``.
    The line is fitted to the creeping branch (the longest run of points with
    ``xi^2 > 0``) and extended to zero. The paper instead draws
    a horizontal line across the peak of ``xi^2`` and averages its two intersections,
    which needs both branches; in these cells the flowing side (``mu > mu_s``) lies
    within about a grain of the inner wall, inside the first ring, and Eq. 10 cannot
    resolve it. NaN when fewer than ten points are on the creeping branch.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = kin.d**2 / kin.xi2
    positive = np.concatenate([[False], inv > 0, [False]])
    edges = np.flatnonzero(np.diff(positive.astype(int)))
    starts, stops = edges[::2], edges[1::2]
    if starts.size == 0:
        return Divergence(float("nan"), float("nan"), float("nan"), float("nan"))
    k = int(np.argmax(stops - starts))
    mu, y = kin.mu[starts[k] : stops[k]], inv[starts[k] : stops[k]]
    if mu.size < 10:
        return Divergence(float("nan"), float("nan"), float("nan"), float("nan"))
    slope, intercept = np.polyfit(mu, y, 1)
    if slope >= 0:
        return Divergence(float("nan"), float("nan"), float(mu.min()), float(mu.max()))
    return Divergence(
        mu_s=float(-intercept / slope),
        A=float(np.sqrt(-1.0 / slope)),
        mu_min=float(mu.min()),
        mu_max=float(mu.max()),
    )


def divergence_estimate(ds: Dataset, n: int = 200, seed: int = 0) -> dict:
    """Kinematic ``mu_s`` and ``A`` (:func:`mu_s_from_divergence`) with bootstrap errors.

    Returns
    -------
    dict
        ``mu_s``, ``A`` (from the data as measured), ``mu_s_sd``, ``A_sd`` (standard
        deviation over ``n`` parametric resamples), ``n`` (resamples that gave a value).
    """

    def analysis(x):
        return mu_s_from_divergence(kinematic_length(x))

    best = analysis(ds)
    draws = [d for d in bootstrap(ds, analysis, n, seed) if np.isfinite(d.mu_s)]
    mu_s = np.array([d.mu_s for d in draws])
    A = np.array([d.A for d in draws])
    return {
        "mu_s": best.mu_s,
        "A": best.A,
        "mu_s_sd": float(mu_s.std(ddof=1)) if mu_s.size > 1 else float("nan"),
        "A_sd": float(A.std(ddof=1)) if A.size > 1 else float("nan"),
        "n": int(mu_s.size),
    }


# --------------------------------------------------------------------------------------
# F(phi), Eq. 11
# --------------------------------------------------------------------------------------


def _fluidity_F(ds: Dataset) -> np.ndarray:
    """``g d / delta_v`` at every ring (NaN where the shear rate is not measured)."""
    g = fourier_shear_rate(ds) / fit_stress(ds).mu(ds.r)
    return g * ds.d / ds.profiles["dv"].to_numpy(float)


def fluidity_function(ds: Dataset, n_boot: int = 200, seed: int = 0) -> dict:
    """``F(phi) = g d / delta_v`` at every ring (Eq. 11), with ``g = gammadot / mu``.

    ``gammadot`` is the Fourier shear rate (:func:`fourier_shear_rate`) and ``mu`` the
    stress ratio of :func:`.stress_fit.fit_stress`. The standard error of ``F`` is the
    spread of ``log F`` over ``n_boot`` parametric resamples
    (:func:`.bootstrap.bootstrap`): it carries the noise of the derivative, of
    ``delta_v`` and of the stresses.

    Parameters
    ----------
    ds : Dataset
        Needs ``phi`` and ``dv`` columns.
    n_boot : int
        Resamples for the standard error.
    seed : int
        Seed of the resamples.

    Returns
    -------
    dict
        ``r``, ``phi``, ``F`` and ``F_se`` at the rings where both the speed and the
        fluctuation are resolved.
    """
    for column in ("phi", "dv"):
        if not ds.has(column):
            raise data_error(
                ds.path / "profiles.csv", f"column {column}", "needed for F(phi) (Eq. 11)"
            )
    F = _fluidity_F(ds)
    prof = ds.profiles
    dv = prof["dv"].to_numpy(float)
    dv_se = prof["dv_se"].to_numpy(float) if ds.has("dv_se") else np.zeros_like(dv)
    phi = prof["phi"].to_numpy(float)
    ok = np.isfinite(F) & (dv >= MIN_SNR * dv_se) & np.isfinite(phi)
    draws = np.array(bootstrap(ds, _fluidity_F, n_boot, seed)).reshape(-1, ds.r.size)
    with np.errstate(invalid="ignore", divide="ignore"):
        log_draws = np.log(draws)
    finite = np.isfinite(log_draws)
    count = finite.sum(axis=0)
    # rings that come out resolved in fewer than 10 resamples get no error bar
    filled = np.where(finite, log_draws, 0.0)
    mean = filled.sum(axis=0) / np.maximum(count, 1)
    var = (np.where(finite, log_draws - mean, 0.0) ** 2).sum(axis=0) / np.maximum(count - 1, 1)
    F_se = np.where(count >= 10, F * np.sqrt(var), np.nan)
    ok &= np.isfinite(F_se)
    return {"r": ds.r[ok], "phi": phi[ok], "F": F[ok], "F_se": F_se[ok]}


__all__ = [
    "MIN_SNR",
    "divergence_estimate",
    "Divergence",
    "KinematicLength",
    "SpeedFit",
    "fit_speed",
    "fluidity_function",
    "fourier_derivative",
    "fourier_shear_rate",
    "kinematic_length",
    "mu_s_from_divergence",
    "resolved",
    "resolved_run",
]

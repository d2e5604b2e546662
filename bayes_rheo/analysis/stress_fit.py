"""The stress and packing fields of a dataset fitted to the paper's profiles (model-free).

The stress ratio ``mu(r) = tau(r) / P`` the kinematic analyses divide by
(:mod:`.kinematics`): ``tau`` from Eq. 9 (eq:tor2), its ``S0`` and ``tau0`` fitted to
every stress the dataset holds (the torque ``tau_i``, the springs ``tau_o``,
photoelastic ``tau(r)``) and ``r0`` to the packing fraction (Eq. 8, eq:pf). Point
estimates by weighted least squares, with standard errors propagated from the
measurements'.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import curve_fit

from bayes_rheo.forward import physics as ph
from bayes_rheo.io.datasets import Dataset, data_error


@dataclass(frozen=True)
class StressFit:
    """Eq. 8 and Eq. 9 fitted to a dataset's packing fraction and stresses.

    Attributes
    ----------
    P : float
        Pressure [Pa]: the weighted mean of the reported ``P`` and any ``P(r)`` profile.
    S0, tau0 : float
        Geometric and basal-friction shear stress [Pa] (weighted least squares).
    S0_se, tau0_se : float
        Their standard errors [Pa], propagated from the stresses' standard errors
        (``r0`` held fixed).
    r0 : float
        Decay length of the packing fraction and of the basal friction [m].
    phi_i, phi0 : float
        Packing fraction at the inner wall and its rise across the cell [-].
    """

    P: float
    S0: float
    tau0: float
    S0_se: float
    tau0_se: float
    r0: float
    phi_i: float
    phi0: float
    R_i: float

    def tau(self, r) -> np.ndarray:
        """Shear stress of Eq. 9 [Pa]."""
        return ph.shear_stress(
            np.asarray(r, float), R_i=self.R_i, S0=self.S0, tau0=self.tau0, r0=self.r0
        )

    def mu(self, r) -> np.ndarray:
        """Stress ratio ``tau / P`` [-]."""
        return self.tau(r) / self.P

    def phi(self, r) -> np.ndarray:
        """Packing fraction of Eq. 8 [-]."""
        return ph.packing_fraction(
            np.asarray(r, float), R_i=self.R_i, phi0=self.phi0, r0=self.r0, phi_i=self.phi_i
        )


def fit_packing(ds: Dataset) -> tuple[float, float, float]:
    """Fit Eq. 8 to ``phi(r)``: return ``(phi_i, phi0, r0)``.

    Raises
    ------
    ValueError
        If the dataset has no ``phi`` column.
    """
    if not ds.has("phi"):
        raise data_error(
            ds.path / "profiles.csv",
            "column phi",
            "needed to fit r0 (Eq. 8); it is missing or empty",
        )
    prof = ds.profiles
    ok = np.isfinite(prof["phi"].to_numpy(float))
    r = ds.r[ok]
    phi = prof["phi"].to_numpy(float)[ok]
    se = prof["phi_se"].to_numpy(float)[ok] if ds.has("phi_se") else None

    def model(r, phi_i, phi0, log_r0):
        return ph.packing_fraction(r, R_i=ds.R_i, phi0=phi0, r0=np.exp(log_r0), phi_i=phi_i)

    p0 = (phi[0], phi[-1] - phi[0], np.log(3 * ds.d))
    (phi_i, phi0, log_r0), _ = curve_fit(model, r, phi, p0=p0, sigma=se, maxfev=10_000)
    return float(phi_i), float(phi0), float(np.exp(log_r0))


def fit_stress(ds: Dataset) -> StressFit:
    """Fit Eq. 9 to every stress measurement of ``ds`` (linear in ``S0``, ``tau0``).

    ``r0`` comes from the packing fraction (:func:`fit_packing`), as in the paper, where
    one ``r0`` enters both Eq. 8 and Eq. 9. The observations are ``tau_i`` at ``R_i``,
    ``tau_o`` at ``R_o`` and the photoelastic ``tau(r)`` rings, each weighted by its
    standard error; ``P`` is the weighted mean of the reported pressure and, where
    present, the photoelastic ``P(r)`` rings.

    Raises
    ------
    ValueError
        If the dataset has fewer than two stress measurements (no ``tau0``).
    """
    phi_i, phi0, r0 = fit_packing(ds)
    radii, values, ses = [], [], []
    if ds.tau_i is not None:
        radii.append(ds.R_i), values.append(ds.tau_i), ses.append(ds.tau_i_se)
    if ds.tau_o is not None:
        radii.append(ds.R_o), values.append(ds.tau_o), ses.append(ds.tau_o_se)
    prof = ds.profiles
    if ds.has("tau"):
        ok = np.isfinite(prof["tau"].to_numpy(float))
        radii.extend(ds.r[ok])
        values.extend(prof["tau"].to_numpy(float)[ok])
        ses.extend(prof["tau_se"].to_numpy(float)[ok])
    if len(values) < 2:
        raise data_error(
            ds.path / "meta.toml",
            "stress",
            "need at least two shear stresses (tau_i, tau_o or a tau(r) profile) to fit "
            "S0 and tau0 of Eq. 9",
        )
    r = np.asarray(radii)
    w = 1.0 / np.asarray(ses)
    design = np.column_stack([(ds.R_i / r) ** 2, 1.0 - np.exp(-(r - ds.R_i) / r0)])
    weighted = design * w[:, None]
    coef, *_ = np.linalg.lstsq(weighted, np.asarray(values) * w, rcond=None)
    se_s0, se_t0 = np.sqrt(np.diag(np.linalg.inv(weighted.T @ weighted)))
    P, P_w = ds.P, ds.P_se**-2
    if ds.has("P"):
        ok = np.isfinite(prof["P"].to_numpy(float))
        wp = prof["P_se"].to_numpy(float)[ok] ** -2
        P = (P * P_w + np.sum(prof["P"].to_numpy(float)[ok] * wp)) / (P_w + wp.sum())
    return StressFit(
        P=float(P),
        S0=float(coef[0]),
        tau0=float(coef[1]),
        S0_se=float(se_s0),
        tau0_se=float(se_t0),
        r0=r0,
        phi_i=phi_i,
        phi0=phi0,
        R_i=ds.R_i,
    )


__all__ = ["StressFit", "fit_packing", "fit_stress"]

"""Model-free analyses: Fourier derivative, Eq. 10, kinematic xi and mu_s, F(phi)."""

import dataclasses

import numpy as np
import pytest

from bayes_rheo.analysis import kinematics as km
from bayes_rheo.analysis import stress_fit
from bayes_rheo.forward import physics as ph
from bayes_rheo.forward.grid import Grid
from bayes_rheo.io.datasets import DatasetError, load_dataset
from bayes_rheo.simulate import DEFAULT_SPEC

DATA = DEFAULT_SPEC.parent


def truth_solution(ds):
    t = ds.truth
    return ph.solve_flow(
        R_i=ds.R_i,
        R_o=ds.R_o,
        d=ds.d,
        rho=ds.rho,
        P=t["P"],
        S0=t["S0"],
        tau0=t["tau0"],
        r0=t["r0"],
        mu_s=t["mu_s"],
        A=t["A"],
        b=t["b"],
        g_i=t["g_i"],
        g_o=t["g_o"],
        grid=Grid.default(ds.R_i, ds.R_o, ds.d),
    )


def truth_stress(ds):
    t = ds.truth
    return stress_fit.StressFit(
        P=t["P"], S0=t["S0"], tau0=t["tau0"], S0_se=0.0, tau0_se=0.0, r0=t["r0"],
        phi_i=t["phi_i"], phi0=t["phi0"], R_i=ds.R_i,
    )  # fmt: skip


def noise_free(ds):
    """The dataset with the true speeds at its rings (1% standard errors), no floor."""
    sol = truth_solution(ds)
    prof = ds.profiles.copy()
    prof["v"] = sol.speed_at(ds.r)
    prof["v_se"] = 0.01 * prof["v"]
    return dataclasses.replace(ds, profiles=prof)


def test_fourier_derivative_of_a_smooth_non_periodic_function():
    x = np.linspace(0.0, 3.0, 121)
    y = np.exp(-x) + 0.3 * x**2
    dy = km.fourier_derivative(y, x[1] - x[0])
    exact = -np.exp(-x) + 0.6 * x
    inner = slice(5, -5)
    assert np.max(np.abs(dy[inner] - exact[inner])) < 2e-3
    # a line is differentiated exactly, even at the ends
    assert np.allclose(km.fourier_derivative(2.0 * x + 1.0, x[1] - x[0]), 2.0)


def test_speed_fit_recovers_eq10_coefficients(bundled):
    ds = bundled[0]
    coef = dict(a3=-2.0e3, a2=1.5e3, a1=-4.0e2, a0=31.0)
    prof = ds.profiles.copy()
    prof["v"] = ph.empirical_speed(ds.r, v0=1.0, **coef)
    prof["v_se"] = 0.05 * prof["v"]
    fit = km.fit_speed(dataclasses.replace(ds, profiles=prof), min_snr=0.0)
    r = np.linspace(ds.R_i, ds.R_o, 50)
    assert np.allclose(fit.v(r), ph.empirical_speed(r, v0=1.0, **coef), rtol=1e-8)
    assert fit.chi2_dof < 1e-12


def test_fourier_shear_rate_matches_the_forward_model(bundled):
    for ds in bundled:
        gd = km.fourier_shear_rate(ds)
        ok = np.isfinite(gd)
        assert ok.sum() >= 10, ds.name
        sol = truth_solution(ds)
        true = np.interp(ds.r[ok], sol.r, sol.gammadot)
        err = np.abs(np.log(gd[ok] / true))
        assert np.median(err) < 0.1, ds.name
        # rings at the tracking floor carry no slope: left out
        assert not np.isfinite(gd[ds.v < 2 * ds.v_se]).any(), ds.name
        # so are the end rings of the run, where the derivative depends on the extension
        run = np.flatnonzero(km.resolved(ds))
        assert np.isnan(gd[0]) and np.isfinite(gd[1]), ds.name
        # noise-free: every ring the derivative reports is right, end neighbours included
        clean = noise_free(ds)
        gd = km.fourier_shear_rate(clean)
        ok = np.isfinite(gd) & (ds.r <= ds.r[run].max())
        err = np.abs(np.log(gd[ok] / np.interp(ds.r[ok], sol.r, sol.gammadot)))
        assert np.median(err) < 0.005 and err.max() < 0.06, (ds.name, err.max())


def test_fourier_shear_rate_needs_even_rings(bundled):
    ds = bundled[2]
    gap = dataclasses.replace(ds, profiles=ds.profiles.drop(index=5).reset_index(drop=True))
    with pytest.raises(DatasetError, match=r"profiles\.csv: column r: rings at r = .* evenly"):
        km.fourier_shear_rate(gap)


def test_stress_fit_recovers_r0_and_eq9(bundled):
    for ds in bundled:
        st = stress_fit.fit_stress(ds)
        t = ds.truth
        assert st.r0 == pytest.approx(t["r0"], rel=0.35), ds.name
        # within 3 standard errors of the wall (or profile) stresses that set them
        assert abs(st.S0 - t["S0"]) < 3 * st.S0_se + 0.02 * t["S0"], ds.name
        assert abs(st.tau0 - t["tau0"]) < 3 * st.tau0_se, ds.name
        assert abs(st.P - t["P"]) < 3 * ds.P_se, ds.name


def test_kinematic_xi_and_mu_s_from_noise_free_profile(bundled):
    """Noise-free speeds and the true stresses: the divergence gives mu_s and A."""
    for ds in bundled:
        clean = noise_free(ds)
        # the rings the measured profile resolves (above the tracking floor)
        speed = km.fit_speed(clean, r_max=km.fit_speed(ds).r_max)
        kin = km.kinematic_length(clean, speed, truth_stress(ds))
        div = km.mu_s_from_divergence(kin)
        assert div.mu_s == pytest.approx(ds.truth["mu_s"], abs=0.005), ds.name
        assert div.A == pytest.approx(ds.truth["A"], rel=0.03), ds.name
        # on the creeping branch xi^2 follows Eq. 7
        creeping = (kin.mu < ds.truth["mu_s"] - 0.03) & (kin.xi2 > 0)
        theory = (ds.truth["A"] * ds.d) ** 2 / (ds.truth["mu_s"] - kin.mu[creeping])
        assert np.median(np.abs(np.log(kin.xi2[creeping] / theory))) < 0.1, ds.name


def test_divergence_estimate_on_bundled_data_covers_truth(bundled):
    z = []
    for ds in bundled:
        est = km.divergence_estimate(ds, n=60, seed=1)
        assert est["n"] >= 50
        assert est["mu_s_sd"] > 0
        z.append(abs(est["mu_s"] - ds.truth["mu_s"]) / est["mu_s_sd"])
    # Vi3's measured P is a 2-sigma low draw: its mu_s is 2.5 sd high
    assert max(z) < 3.5 and sum(x < 2 for x in z) >= 6, np.round(z, 2)


def test_fluidity_function_matches_the_simulated_F(bundled):
    z = []
    for ds in bundled:
        F = km.fluidity_function(ds, n_boot=100)
        assert F["F"].size >= 10, ds.name
        true = ds.truth["F_slope"] * (ds.truth["phi_rcp"] - F["phi"])
        assert np.median(np.abs(np.log(F["F"] / true))) < 0.2, ds.name
        # the bootstrap error carries at least the 10% noise of delta_v
        assert np.median(F["F_se"] / F["F"]) > 0.1, ds.name
        z.extend(np.log(F["F"] / true) / (F["F_se"] / F["F"]))
    # calibrated: the generating F (at the measured phi) within 2 standard errors
    assert np.mean(np.abs(z) < 2) > 0.8


def test_missing_columns_name_the_file(tmp_path):
    ds = load_dataset(DATA / "acrylic-circle-10kPa")
    bare = dataclasses.replace(ds, profiles=ds.profiles[["r", "v", "v_se"]])
    with pytest.raises(DatasetError, match=r"profiles\.csv: column phi: needed"):
        stress_fit.fit_stress(bare)
    with pytest.raises(DatasetError, match=r"profiles\.csv: column phi: needed"):
        km.fluidity_function(bare)
    few = dataclasses.replace(ds, profiles=ds.profiles.iloc[:4])
    with pytest.raises(ValueError, match="Eq. 10 needs at least 6"):
        km.fit_speed(few)

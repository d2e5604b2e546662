"""Forward model against closed forms, an independent solver and physical limits."""

import numpy as np
import pytest
from scipy.integrate import quad, solve_bvp
from scipy.optimize import brentq
from scipy.special import i0e, i1e, k0e, k1e

from bayes_rheo.forward import physics as ph
from bayes_rheo.forward.grid import Grid
from bayes_rheo.forward.numerov import fluidity_system, solve_tridiagonal
from bayes_rheo.forward.params import YIELD_SMOOTHING

R_I, R_O = 0.1, 0.27
TOL = 1e-6
ACRYLIC = dict(R_i=R_I, R_o=R_O, d=0.0085, rho=1140.0, P=1.0e4, tau0=300.0, r0=0.03)


def rings(R_i, R_o, d):
    """Ring centres every d/2, as in the datasets."""
    return np.arange(R_i + d / 4, R_o - d / 8, d / 2)


def homogeneous(n, *, mu, mu_s, A, d, g_i, g_o, inner="dirichlet", nu=0.5):
    grid = Grid.make(R_I, R_O, n)
    system = fluidity_system(
        lambda r: mu + 0.0 * r,
        grid=grid,
        mu_s=mu_s,
        A=A,
        b=1.0,
        T=1e-3,
        d=d,
        g_i=g_i,
        g_o=g_o,
        inner=inner,
        nu=nu,
    )
    return grid, solve_tridiagonal(*system) / grid.sqrtP


def bessel_solution(r, xi, g_i, g_o, inner="dirichlet"):
    """g = c1 I0(r/xi) + c2 K0(r/xi), written with scaled Bessel functions."""
    a, b = R_I / xi, R_O / xi
    x = r / xi
    # basis normalised at the walls to avoid overflow: p(x) = I0(x)/I0(b), q(x) = K0(x)/K0(a)
    p = i0e(x) / i0e(b) * np.exp(x - b)
    q = k0e(x) / k0e(a) * np.exp(a - x)
    pa, qb = i0e(a) / i0e(b) * np.exp(a - b), k0e(b) / k0e(a) * np.exp(a - b)
    if inner == "dirichlet":  # p(a) c1 + c2 = g_i ; c1 + q(b) c2 = g_o
        M = np.array([[pa, 1.0], [1.0, qb]])
        c1, c2 = np.linalg.solve(M, [g_i, g_o])
    else:  # g'(a) = 0: c1 p'(a) + c2 q'(a) = 0
        dpa = i1e(a) / i0e(b) * np.exp(a - b)
        dqa = -k1e(a) / k0e(a)
        M = np.array([[dpa, dqa], [1.0, qb]])
        c1, c2 = np.linalg.solve(M, [0.0, g_o])
    return c1 * p + c2 * q


# interior scheme fourth order; the zero-flux wall closure is third order
@pytest.mark.parametrize("inner, order", [("dirichlet", 3.8), ("zero_flux", 2.5)])
def test_constant_mu_matches_bessel_closed_form_with_convergence_order(inner, order):
    mu, mu_s, A, d = 0.2, 0.26, 0.3, 0.008
    xi = A * d / np.sqrt(mu_s - mu)
    errors = []
    ns = [40, 80, 160, 320]
    for n in ns:
        grid, g = homogeneous(n, mu=mu, mu_s=mu_s, A=A, d=d, g_i=2.0, g_o=0.05, inner=inner)
        exact = bessel_solution(grid.r, xi, 2.0, 0.05, inner)
        errors.append(np.max(np.abs(g / exact - 1.0)))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert errors[-1] < 1e-8
    assert np.all(orders > order), (errors, orders)


@pytest.mark.parametrize("nu", [0.3, 0.75])
def test_a_free_exponent_sets_the_length_of_the_bessel_closed_form(nu):
    # xi = A d |mu - mu_s|^-nu (the distance from yield smoothed by YIELD_SMOOTHING): the
    # constant-mu solution is the Bessel one at that length
    mu, mu_s, A, d = 0.2, 0.26, 0.3, 0.008
    xi = A * d / ((mu_s - mu) ** 2 + YIELD_SMOOTHING**2) ** (nu / 2)
    assert xi / (A * d / (mu_s - mu) ** nu) - 1.0 == pytest.approx(
        -nu * 1e-6 / 0.06**2 / 2, rel=1e-3
    )
    assert abs(ph.cooperative_length(mu, mu_s=mu_s, A=A, d=d, nu=nu) / xi - 1.0) < 1e-14
    grid, g = homogeneous(320, mu=mu, mu_s=mu_s, A=A, d=d, g_i=2.0, g_o=0.05, nu=nu)
    exact = bessel_solution(grid.r, xi, 2.0, 0.05)
    assert np.max(np.abs(g / exact - 1.0)) < 1e-8


def test_exact_for_constant_coefficients_whatever_the_step():
    # with xi shorter than a cell the scheme must still decay at the exact rate
    mu, mu_s, A, d = 0.1, 0.3, 0.1, 0.004
    xi = A * d / np.sqrt(mu_s - mu)
    grid, g = homogeneous(40, mu=mu, mu_s=mu_s, A=A, d=d, g_i=1.0, g_o=0.0)
    assert (R_O - R_I) / 40 > xi
    exact = bessel_solution(grid.r, xi, 1.0, 0.0)
    big = exact > 1e-250
    assert np.all(g >= 0)
    # only the cylindrical term varies: the error stays far below the decay itself
    np.testing.assert_allclose(g[big], exact[big], rtol=2e-3)


def independent_bvp(params, r_eval, inner="dirichlet"):
    """Cooperative model solved by scipy's solve_bvp for (g, g', omega)."""
    p = dict(params)
    T = ph.microscopic_time(p["d"], p["rho"], p["P"])

    def mu_of(r):
        return ph.shear_stress(r, R_i=p["R_i"], S0=p["S0"], tau0=p["tau0"], r0=p["r0"]) / p["P"]

    def rhs(r, y):
        g, gp, _ = y
        mu = mu_of(r)
        nu = p.get("nu", 0.5)
        if nu == 0.5:
            kappa = np.abs(mu - p["mu_s"]) / (p["A"] * p["d"]) ** 2
        else:  # a free exponent: the distance from yield smoothed as the scheme's
            kappa = ((mu - p["mu_s"]) ** 2 + YIELD_SMOOTHING**2) ** nu / (p["A"] * p["d"]) ** 2
        g_loc = ph.local_fluidity(mu, mu_s=p["mu_s"], b=p["b"], T=T)
        return np.vstack([gp, kappa * (g - g_loc) - gp / r, -2.0 * mu * g / r])

    def bc(ya, yb):
        left = ya[0] - p["g_i"] if inner == "dirichlet" else ya[1]
        return np.array([left, yb[0] - p["g_o"], yb[2]])

    r = np.linspace(p["R_i"], p["R_o"], 4001)
    y0 = np.vstack([p["g_i"] * np.exp(-(r - p["R_i"]) / 0.01), np.zeros_like(r), np.zeros_like(r)])
    sol = solve_bvp(rhs, bc, r, y0, tol=TOL, max_nodes=300_000)
    assert sol.success, sol.message
    return r_eval * sol.sol(r_eval)[2]


@pytest.mark.parametrize(
    "ratio, A, b, g_o, inner, nu",
    [
        (1.02, 0.28, 1.1, 1e-4, "dirichlet", 0.5),  # acrylic ellipses, flowing at the wall
        (0.95, 0.13, 1.1, 0.0, "dirichlet", 0.5),  # creeping, short cooperative length
        (1.08, 0.45, 0.6, 1e-3, "dirichlet", 0.5),
        (1.04, 0.3, 1.0, 0.0, "zero_flux", 0.5),
        # the cooperative length's exponent free, on either side of 1/2 (the distance from
        # yield smoothed by YIELD_SMOOTHING, in both solvers)
        (1.02, 0.28, 1.1, 1e-4, "dirichlet", 0.35),
        (1.08, 0.45, 0.6, 1e-3, "dirichlet", 0.8),
        (1.04, 0.3, 1.0, 0.0, "zero_flux", 0.35),
    ],
)
def test_agrees_with_scipy_solve_bvp(ratio, A, b, g_o, inner, nu):
    params = dict(ACRYLIC, S0=ratio * 0.24 * 1e4, mu_s=0.24, A=A, b=b, g_i=1.0, g_o=g_o, nu=nu)
    r = rings(R_I, R_O, params["d"])
    v = ph.speed_profile(r, inner=inner, **params)
    v_ref = independent_bvp(params, r, inner)
    keep = v_ref >= 1e-6 * v_ref.max()
    assert keep.sum() > 10
    err = np.max(np.abs(np.log(v[keep] / v_ref[keep])))
    assert err < 1e-3, err


def test_no_flow_below_yield_with_static_walls():
    params = dict(ACRYLIC, S0=0.9 * 0.24e4, mu_s=0.24, A=0.3, b=1.0, g_i=0.0, g_o=0.0)
    sol = ph.solve_flow(**params)
    assert np.all(sol.mu < 0.24)
    assert np.all(sol.g == 0.0) and np.all(sol.v == 0.0)
    assert np.all(ph.speed_profile(rings(R_I, R_O, 0.0085), **params) == 0.0)


def test_small_A_approaches_the_local_law_away_from_walls():
    # strongly sheared: mu > mu_s over the inner half of the cell
    params = dict(ACRYLIC, tau0=0.0, S0=2.0 * 0.24e4, mu_s=0.24, b=1.0, g_i=0.0, g_o=0.0)
    sol = ph.solve_flow(A=0.002, grid=Grid.make(R_I, R_O, 2000), **params)
    xi = ph.cooperative_length(sol.mu, mu_s=0.24, A=0.002, d=0.0085)
    r_c = R_I * np.sqrt(2.0)  # mu = mu_s
    far = (sol.r - R_I > 20 * xi) & (r_c - sol.r > 20 * xi) & (sol.mu > 0.24)
    assert far.sum() > 100
    np.testing.assert_allclose(sol.g[far], sol.g_loc[far], rtol=2e-3)
    # and the shear rate follows the local law I = (mu - mu_s)/b there
    np.testing.assert_allclose(
        sol.I[far], ph.local_inertial_number(sol.mu[far], mu_s=0.24, b=1.0), rtol=2e-3
    )


def test_zero_flux_wall_has_flat_fluidity():
    params = dict(ACRYLIC, S0=1.05 * 0.24e4, mu_s=0.24, A=0.3, b=1.0, g_i=123.0, g_o=0.0)
    sol = ph.solve_flow(inner="zero_flux", grid=Grid.make(R_I, R_O, 2000), **params)
    h = sol.r[1] - sol.r[0]
    slope_wall = (-3.0 * sol.g[0] + 4.0 * sol.g[1] - sol.g[2]) / (2.0 * h)  # second order
    slope_bulk = np.max(np.abs(np.diff(sol.g))) / h
    assert abs(slope_wall) < 5e-3 * slope_bulk
    assert np.all(sol.g >= 0) and sol.g[0] < 123.0  # g_i is ignored by a zero-flux wall


def test_speed_is_monotone_and_vanishes_at_the_outer_wall():
    params = dict(ACRYLIC, S0=1.02 * 0.24e4, mu_s=0.24, A=0.28, b=1.1, g_i=1.5, g_o=1e-3)
    sol = ph.solve_flow(**params)
    assert sol.v[-1] == 0.0
    assert np.all(np.diff(sol.v / sol.r) <= 0)
    assert np.all(sol.v[:-1] > 0)


def sweep_cases(n_cases, seed):
    rng = np.random.default_rng(seed)
    cells = [(0.1, 0.27), (0.05, 0.15), (0.2, 0.3), (0.1, 0.4)]
    for k in range(n_cases):
        R_i, R_o = cells[k % len(cells)]
        d = min(rng.uniform(0.004, 0.012), (R_o - R_i) / 12)
        P = np.exp(rng.uniform(np.log(500.0), np.log(2e4)))
        mu_s = rng.uniform(0.15, 0.35)
        T = ph.microscopic_time(d, 1100.0, P)
        g_i = np.exp(rng.uniform(np.log(1e-5), np.log(1e-2))) / T
        yield dict(
            R_i=R_i,
            R_o=R_o,
            d=d,
            rho=1100.0,
            P=P,
            S0=rng.uniform(0.9, 1.1) * mu_s * P,
            tau0=0.0 if k % 5 == 0 else rng.uniform(0.0, 0.1) * P,
            r0=rng.uniform(1.0, 6.0) * d,
            mu_s=mu_s,
            A=np.exp(rng.uniform(np.log(0.1), np.log(0.6))),
            b=np.exp(rng.uniform(np.log(0.5), np.log(2.0))),
            g_i=g_i,
            g_o=g_i * np.exp(rng.uniform(np.log(1e-6), np.log(1e-2))) if k % 3 else 0.0,
            inner="zero_flux" if k % 7 == 0 else "dirichlet",
        )


def log_speed_error(params, refine=8):
    r = rings(params["R_i"], params["R_o"], params["d"])
    grid = Grid.default(params["R_i"], params["R_o"], params["d"])
    v = ph.speed_profile(r, grid=grid, **params)
    fine = Grid.make(params["R_i"], params["R_o"], refine * grid.n)
    v_ref = ph.speed_profile(r, grid=fine, **params)
    if v_ref.max() <= 0:
        return 0.0
    keep = v_ref >= 1e-6 * v_ref.max()
    return float(np.max(np.abs(np.log(v[keep] / v_ref[keep]))))


def test_default_resolution_accuracy_over_parameter_sweep():
    cases = list(sweep_cases(120, seed=7))
    errors = np.array([log_speed_error(p) for p in cases])
    zero_flux = np.array([p["inner"] == "zero_flux" for p in cases])
    assert np.all(np.isfinite(errors))
    assert errors[~zero_flux].max() <= 1e-3, errors[~zero_flux].max()
    # zero-flux walls with a yielded layer thinner than a cell converge less evenly
    assert errors[zero_flux].max() <= 5e-3, errors[zero_flux].max()
    assert np.quantile(errors, 0.9) <= 5e-4


def test_grid_rejects_bad_geometry():
    with pytest.raises(ValueError, match="R_i < R_o"):
        Grid.make(0.3, 0.2, 100)
    with pytest.raises(ValueError, match="at least 8"):
        Grid.make(0.1, 0.2, 4)
    with pytest.raises(ValueError, match="radii must lie"):
        ph.speed_profile(
            np.array([0.5]), **dict(ACRYLIC, S0=2400.0, mu_s=0.24, A=0.3, b=1.0, g_i=1.0, g_o=0.0)
        )


def test_empirical_speed_and_packing_fraction_closed_forms():
    r = np.linspace(R_I, R_O, 5)
    v = ph.empirical_speed(r, v0=0.01, a3=1.0, a2=-2.0, a1=-30.0, a0=3.0)
    np.testing.assert_allclose(np.log(v / 0.01), r**3 - 2 * r**2 - 30 * r + 3)
    phi = ph.packing_fraction(r, R_i=R_I, phi0=0.05, r0=0.02, phi_i=0.78)
    assert phi[0] == pytest.approx(0.78) and phi[-1] == pytest.approx(0.83, abs=1e-3)


@pytest.mark.filterwarnings("error")
def test_zero_stress_ratio_is_no_local_flow_not_nan():
    # S0 = 0 and tau0 = 0: mu = 0 everywhere, a constant-mu case with a closed form:
    # g = c1 I0(r/xi) + c2 K0(r/xi) with xi = A d / sqrt(mu_s), and gammadot = mu g = 0
    params = dict(ACRYLIC, S0=0.0, tau0=0.0, mu_s=0.24, A=0.3, b=1.0, g_i=2.0, g_o=0.05)
    sol = ph.solve_flow(**params, grid=Grid.make(R_I, R_O, 320))
    xi = params["A"] * params["d"] / np.sqrt(params["mu_s"])
    np.testing.assert_allclose(sol.g, bessel_solution(sol.r, xi, 2.0, 0.05), rtol=1e-9)
    assert np.all(sol.g_loc == 0.0) and np.all(sol.gammadot == 0.0) and np.all(sol.v == 0.0)


@pytest.mark.filterwarnings("error")
def test_basal_friction_only_has_zero_stress_at_the_inner_wall():
    # S0 = 0 with basal friction: mu(R_i) = 0, yielded further out where tau0 / P > mu_s
    params = dict(ACRYLIC, S0=0.0, tau0=3.0e3, r0=0.01, mu_s=0.24, A=0.3, b=1.0, g_i=0.5)
    params["g_o"] = 0.0
    r = rings(R_I, R_O, params["d"])
    v = ph.speed_profile(r, **params)
    sol = ph.solve_flow(**params)
    assert sol.mu[0] == 0.0 and np.any(sol.g_loc > 0)
    assert np.all(np.isfinite(v)) and np.all(v >= 0) and v.max() > 0
    v_ref = independent_bvp(params, r)
    keep = v_ref >= 1e-6 * v_ref.max()
    assert np.max(np.abs(np.log(v[keep] / v_ref[keep]))) < 1e-3


def _local_omega_without_basal_friction(x, *, R_i, P, S0, mu_s, b, T):
    """The local rheology's angular velocity at ``tau0 = 0``, in closed form.

    ``omega = 2 mu_s / (b T) f(x / r_f)`` short of the front ``r_f = R_i sqrt(S0 / (P
    mu_s))``, ``f(u) = (1 - u^2) / (2 u^2) + log u``; near the front, where the two terms
    cancel, its series ``sum_m ((m + 1) / 2 - 1 / m) eps^m`` in ``eps = 1 - u``.
    """
    rf = R_i * np.sqrt(S0 / (P * mu_s))
    u = x / rf
    eps = 1.0 - u
    m = np.arange(2, 80)[:, None]
    series = np.sum(((m + 1) / 2 - 1 / m) * np.abs(eps) ** m, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        direct = (1 - u**2) / (2 * u**2) + np.log(u)
    f = np.where(eps < 0.2, series, direct)
    return np.where(x < rf, 2 * mu_s / (b * T) * f, 0.0)


def test_local_rheology_speeds_are_the_closed_form_up_to_the_front():
    cell = dict(R_i=0.08, R_o=0.20, d=0.006, rho=1150.0)
    kw = dict(P=5000.0, S0=1620.0, tau0=0.0, r0=0.02, mu_s=0.24, A=0.0, b=1.6, g_i=0, g_o=0)
    T = ph.microscopic_time(cell["d"], cell["rho"], kw["P"])
    rf = cell["R_i"] * np.sqrt(kw["S0"] / (kw["P"] * kw["mu_s"]))
    x = np.r_[cell["R_i"] + cell["d"] * (0.25 + 0.5 * np.arange(5)),
              rf - cell["d"] * np.array([1e-2, 1e-4, 1e-6]), rf * (1 + 1e-9), 0.15]  # fmt: skip
    exact = _local_omega_without_basal_friction(
        x, R_i=cell["R_i"], P=kw["P"], S0=kw["S0"], mu_s=kw["mu_s"], b=kw["b"], T=T
    )
    v = ph.solve_flow(**cell, **kw, rheology="local").speed_at(x)
    # to rounding: near the front mu - mu_s ~ 2 mu_s (r_f - x) / r_f, rounded at 1e-16 of mu
    short = x < rf
    rounding = 1e-16 * rf / (rf - x[short])
    assert np.all(np.abs(v[short] / (x * exact)[short] - 1) < 1e-12 + 1e3 * rounding)
    assert np.all(v[x > rf] == 0.0)
    # with basal friction, against scipy's adaptive quadrature of the same integrand
    kw["tau0"] = 400.0
    sol = ph.solve_flow(**cell, **kw, rheology="local")
    stress = dict(R_i=cell["R_i"], S0=kw["S0"], tau0=kw["tau0"], r0=kw["r0"])

    def integrand(s):
        return 2 * max(ph.shear_stress(s, **stress) / kw["P"] - kw["mu_s"], 0) / (kw["b"] * T * s)

    front = brentq(lambda s: ph.shear_stress(s, **stress) / kw["P"] - kw["mu_s"], rf, 0.15)
    for xi in [*x[:4], front - 1e-2 * cell["d"], front - 1e-4 * cell["d"]]:
        ref = xi * quad(integrand, xi, front, epsabs=0, epsrel=1e-13)[0]
        assert sol.speed_at(np.array([xi]))[0] == pytest.approx(ref, rel=1e-9)
    assert sol.speed_at(np.array([front * (1 + 1e-9)]))[0] == 0.0
    with pytest.raises(ValueError, match="target radii"):
        sol.speed_at(np.array([cell["R_i"] - 1e-3]))

"""The gradient model's forward solve, checked where its equation can be checked.

The equation rests on a transcription (bayes_rheo.forward.gradient), so the checks are
the published properties and an independent solver: the uniform-stress limit, the two
relaxation lengths diverging as |mu - mu_s|^(-1/2) on both sides of yield, and scipy's
collocation solver (solve_bvp) on the same boundary-value problem.
"""

import numpy as np
import pytest
from scipy.integrate import cumulative_simpson, solve_bvp

from bayes_rheo.forward.gradient import (
    JACOBIAN_PARAMS,
    log_speed_jacobian,
    relaxation_lengths,
    solve_gradient_flow,
    solve_inertial_number,
)
from bayes_rheo.forward.grid import Grid

#: A cell like the bundled acrylic runs: 6 mm grains, 6.35-19.05 cm.
CELL = dict(R_i=0.0635, R_o=0.1905, d=0.006, rho=1200.0, P=1e4, tau0=500.0, r0=0.02)
RHEOLOGY = dict(mu_s=0.25, A=0.3, b=1.0)
#: The inner wall's stress ratio and I: creeping (a latent wall below yield), a
#: transitional wall a grain past yield, a wall flowing over several grains.
CASES = {
    "creeping": dict(S0=2300.0, I_i=1e-4),
    "transitional": dict(S0=2700.0, I_i=0.02),
    "flowing": dict(S0=4000.0, I_i=0.15),
}


def _independent(case: dict, r_eval: np.ndarray) -> np.ndarray:
    """log v at ``r_eval`` from solve_bvp on (u, u'), u = log I, and Simpson's rule."""
    c, k = CELL, RHEOLOGY
    a2 = (k["A"] * c["d"]) ** 2

    def mu(r):
        tau = case["S0"] * (c["R_i"] / r) ** 2 + c["tau0"] * (
            1 - np.exp(-(r - c["R_i"]) / c["r0"])
        )
        return tau / c["P"]

    def rhs(r, y):
        u, q = y
        source = 1.0 - mu(r) / (k["mu_s"] + k["b"] * np.exp(u))
        return np.vstack([q, source / a2 - q * q - q / r])

    u_i, u_o = np.log(case["I_i"]), np.log(1e-12)

    def bc(ya, yb):
        return np.array([ya[0] - u_i, yb[0] - u_o])

    r = np.linspace(c["R_i"], c["R_o"], 400)
    guess = np.vstack([u_i + (u_o - u_i) * (r - r[0]) / (r[-1] - r[0]), np.zeros_like(r)])
    sol = solve_bvp(rhs, bc, r, guess, tol=1e-6, max_nodes=1_000_000)
    assert sol.success, sol.message
    fine = np.linspace(c["R_i"], c["R_o"], 200001)
    gammadot = np.exp(sol.sol(fine)[0]) / (c["d"] / np.sqrt(c["P"] / c["rho"]))
    # omega(r) = int_r^R_o 2 gammadot / s ds; v = r omega
    outward = cumulative_simpson(2 * gammadot / fine, x=fine, initial=0.0)
    omega = outward[-1] - outward
    return np.log(np.interp(r_eval, fine, fine * omega))


@pytest.mark.parametrize("name", CASES)
def test_the_solve_matches_an_independent_collocation_solver(name):
    case = CASES[name]
    sol = solve_gradient_flow(**CELL, **RHEOLOGY, **case, I_o=1e-12)
    # the rings a tracked run resolves: from half a grain out to where v is ~1e-9 m/s
    r = CELL["R_i"] + CELL["d"] * (0.5 + np.arange(30))
    v = sol.speed_at(r)
    keep = v > 1e-9
    assert keep.sum() >= 5
    err = np.max(np.abs(np.log(v[keep]) - _independent(case, r[keep])))
    assert err <= 1e-3, f"{name}: max |d log v| = {err:.2e}"


@pytest.mark.parametrize("walls", [("dirichlet", "dirichlet"), ("zero_flux", "zero_flux")])
def test_under_uniform_stress_the_local_law_holds_exactly(walls):
    grid = Grid.default(0.05, 0.1, 0.004, 16)
    mu, local = 0.4, (0.4 - 0.25) / 1.0
    inertial, _ = solve_inertial_number(
        np.full(grid.r.shape, mu), grid=grid, d=0.004, mu_s=0.25, A=0.5, b=1.0,
        I_i=local, I_o=local, inner=walls[0], outer=walls[1],
    )  # fmt: skip
    np.testing.assert_allclose(inertial, local, rtol=1e-10)


def _measured_length(mu: float, *, below: bool) -> float:
    """Decay length of a small wall disturbance of the uniform solution, on a flat cell."""
    mu_s, A, b, d = 0.25, 0.4, 1.0, 1e-3
    predicted = float(relaxation_lengths(mu, mu_s=mu_s, A=A, d=d))
    R_i = 1e4 * predicted  # curvature negligible: the decay is that of the flat equation
    grid = Grid.make(R_i, R_i + 40 * predicted, 4000)
    local = (mu - mu_s) / b
    base = 1e-8 if below else local  # below yield: I -> 0 linearly; above: I -> local
    inertial, _ = solve_inertial_number(
        np.full(grid.r.shape, mu), grid=grid, d=d, mu_s=mu_s, A=A, b=b,
        I_i=base * (1e3 if below else 1 + 1e-4), I_o=base,
        outer="dirichlet" if below else "zero_flux",
    )  # fmt: skip
    x = grid.r - R_i
    excess = inertial - (0.0 if below else local)
    window = (x > 5 * predicted) & (x < 15 * predicted)
    slope = np.polyfit(x[window], np.log(excess[window]), 1)[0]
    return -1.0 / slope / predicted


@pytest.mark.parametrize("gap", [1e-3, 1e-2, 1e-1])
@pytest.mark.parametrize("below", [True, False], ids=["below", "above"])
def test_relaxation_lengths_diverge_as_the_inverse_root_of_the_distance_to_yield(gap, below):
    ratio = _measured_length(0.25 - gap if below else 0.25 + gap, below=below)
    assert abs(ratio - 1.0) <= 0.05, f"measured / predicted length {ratio:.4f}"


def test_a_dirichlet_wall_needs_a_positive_inertial_number():
    with pytest.raises(ValueError, match="inner wall"):
        solve_gradient_flow(**CELL, **RHEOLOGY, S0=3000.0, I_i=0.0, I_o=1e-12)


@pytest.mark.parametrize("name", CASES)
def test_the_jacobian_of_log_v_is_the_finite_differences_of_the_solve(name):
    flow = {**CELL, **RHEOLOGY, **CASES[name], "I_o": 1e-12, "tol": 1e-14}
    r = CELL["R_i"] + CELL["d"] * (0.5 + np.arange(12))
    log_v, jac = log_speed_jacobian(r, **flow)
    assert jac.shape == (r.size, len(JACOBIAN_PARAMS))
    for j, param in enumerate(JACOBIAN_PARAMS):
        step = 1e-6 * flow[param]
        up = np.log(solve_gradient_flow(**{**flow, param: flow[param] + step}).speed_at(r))
        down = np.log(solve_gradient_flow(**{**flow, param: flow[param] - step}).speed_at(r))
        fd = (up - down) / (2 * step)
        # as elasticities, d log v / d log theta: every parameter on one scale
        exact, numeric = flow[param] * jac[:, j], flow[param] * fd
        err = np.max(np.abs(exact - numeric)) / (np.max(np.abs(numeric)) + 1.0)
        assert err <= 1e-5, f"{name}: d log v / d log {param}: error {err:.1e}"
    np.testing.assert_allclose(
        log_v, np.log(solve_gradient_flow(**flow).speed_at(r)), rtol=0, atol=1e-12
    )


def test_a_wall_far_below_its_local_inertial_number_converges_with_the_grid():
    # a wall past yield (mu_w = 0.84 against mu_s = 0.28) held at I = 1.3e-4, 5000 times
    # below its local I: Newton overshoots its boundary layer at 8 intervals per grain and
    # the continuation solves it; second order against 256 per grain
    cell = dict(R_i=0.06, R_o=0.16, d=0.004, rho=2500.0, P=4000.0, tau0=120.0, r0=0.012)
    flow = dict(**cell, S0=3 * 0.28 * 4000.0, mu_s=0.28, A=0.6, b=0.9, I_i=1.3e-4, I_o=2e-9)
    r = cell["R_i"] + cell["d"] * (0.5 + np.arange(24))
    ref = np.log(solve_gradient_flow(**flow, cells_per_grain=256).speed_at(r))
    errors = []
    for cells in (8, 16, 32):
        sol = solve_gradient_flow(**flow, cells_per_grain=cells)
        errors.append(np.max(np.abs(np.log(sol.speed_at(r)) - ref)))
        assert sol.attempt == (2 if cells == 8 else 1)  # which of the two solved
    assert errors[0] < 5e-3 and errors[2] < 2e-4
    assert 3.5 < errors[0] / errors[1] < 4.5 and 3.5 < errors[1] / errors[2] < 4.5


#: The wall past yield held far below its local I (see the test above), for the kernel.
HELD = dict(
    cell=dict(R_i=0.06, R_o=0.16, d=0.004, rho=2500.0, P=4000.0, tau0=120.0, r0=0.012),
    rheology=dict(mu_s=0.28, A=0.6, b=0.9),
    case=dict(S0=3 * 0.28 * 4000.0, I_i=1.3e-4),
)


#: Local-looking data's corner: A far below the prior's bulk, a creep of hundreds of decades.
SMALL = dict(rheology={**RHEOLOGY, "A": 0.005}, case=dict(S0=4000.0, I_i=0.075))


def _kernel_inputs(name: str, *, inner: str = "dirichlet", cells: int = 8):
    """One dataset's kernel inputs for a case: the walls' I as fluidities ``I / (mu_w T)``."""
    from bayes_rheo.forward import kernel

    if name == "held":
        c, k, case = HELD["cell"], HELD["rheology"], HELD["case"]
    elif name == "small":
        c, k, case = CELL, SMALL["rheology"], SMALL["case"]
    else:
        c, k, case = CELL, RHEOLOGY, CASES[name]
    T = c["d"] / np.sqrt(c["P"] / c["rho"])
    grid = Grid.default(c["R_i"], c["R_o"], c["d"], cells)
    mu = (case["S0"] * (c["R_i"] / grid.r) ** 2 + c["tau0"] * (
        1 - np.exp(-(grid.r - c["R_i"]) / c["r0"])
    )) / c["P"]  # fmt: skip
    g_i, g_o = case["I_i"] / (mu[0] * T), 1e-12 / (mu[-1] * T)
    row = dict(P=c["P"], S0=case["S0"], tau0=c["tau0"], r0=c["r0"], **k, g_i=g_i, g_o=g_o, nu=0.5)
    params = np.array([[row[p] for p in kernel.PARAMS]])
    layout = kernel.layout(
        R_i=c["R_i"], R_o=c["R_o"], d=c["d"], rho=c["rho"], n=grid.n, inner=inner,
        rheology="gradient",
    )[None]  # fmt: skip
    r = c["R_i"] + c["d"] * (0.5 + np.arange(12))
    return params, layout, np.array([0, r.size]), r, grid, row


@pytest.mark.parametrize("name", [*CASES, "held", "small"])
def test_the_kernel_is_the_reference_solve_and_its_jacobian_the_finite_differences(name):
    # "held": the reference's Newton fails at 8 per grain, its continuation solves it;
    # "small": A = 0.005, I underflowing to the solve's floor mid-cell
    from bayes_rheo.forward import kernel

    # (the spec's 16 per grain for "small": at 8, Newton steps into negative I there)
    params, layout, offsets, r, grid, row = _kernel_inputs(
        name, cells=16 if name == "small" else 8
    )
    log_v, jac = kernel.log_speed_batch(params, layout, offsets, r)
    cell, rheology = {
        "held": (HELD["cell"], HELD["rheology"]),
        "small": (CELL, SMALL["rheology"]),
    }.get(name, (CELL, RHEOLOGY))
    T = cell["d"] / np.sqrt(cell["P"] / cell["rho"])
    ref = solve_gradient_flow(
        **cell, **rheology, S0=row["S0"], I_i=row["g_i"] * row["S0"] / cell["P"] * T,
        I_o=row["g_o"] * (row["S0"] * (cell["R_i"] / cell["R_o"]) ** 2 + cell["tau0"] * (
            1 - np.exp(-(cell["R_o"] - cell["R_i"]) / cell["r0"])
        )) / cell["P"] * T, grid=grid,
    )  # fmt: skip
    assert ref.attempt == (2 if name == "held" else 1)
    np.testing.assert_allclose(log_v, np.log(ref.speed_at(r)), rtol=0, atol=1e-10)
    assert np.all(jac[:, kernel.PARAMS.index("nu")] == 0.0)
    for j, param in enumerate(kernel.PARAMS[:-1]):
        step = 1e-6 * params[0, j]
        up, down = params.copy(), params.copy()
        up[0, j] += step
        down[0, j] -= step
        fd = (
            kernel.log_speed_batch(up, layout, offsets, r)[0]
            - kernel.log_speed_batch(down, layout, offsets, r)[0]
        ) / (2 * step)
        exact, numeric = params[0, j] * jac[:, j], params[0, j] * fd
        err = np.max(np.abs(exact - numeric)) / (np.max(np.abs(numeric)) + 1.0)
        assert err <= 1e-5, f"{name}: d log v / d log {param}: error {err:.1e}"


def test_the_kernel_fails_a_solve_with_nan_not_a_wrong_flow():
    from bayes_rheo.forward import kernel

    params, layout, offsets, r, _, _ = _kernel_inputs("flowing")
    bad = params.copy()
    bad[0, kernel.PARAMS.index("g_i")] = 0.0  # a Dirichlet wall needs I > 0
    assert np.all(np.isnan(kernel.log_speed_batch(bad, layout, offsets, r)[0]))
    # a no-flux inner wall needs no I: the same flow solves
    free = kernel.layout(**{k: layout[0, i] for i, k in enumerate(kernel.LAYOUT[:4])},
                         n=int(layout[0, 4]), inner="zero_flux", rheology="gradient")  # fmt: skip
    assert np.all(np.isfinite(kernel.log_speed_batch(bad, free[None], offsets, r)[0]))


@pytest.mark.parametrize("A", [0.02, 0.005])
def test_a_small_amplitude_solves_by_newton_to_the_local_law_with_a_deep_creep(A):
    # Local data pull A towards 0: the creep beyond yield then falls hundreds of decades
    # between the walls (below 1e-300 mid-cell), and the yielded layer is the local law
    # a few relaxation lengths from the wall.
    grid = Grid.default(CELL["R_i"], CELL["R_o"], CELL["d"], 16)
    r = grid.r
    S0, mu_s, b = 4000.0, RHEOLOGY["mu_s"], RHEOLOGY["b"]
    mu = S0 * (CELL["R_i"] / r) ** 2 + CELL["tau0"] * (1 - np.exp(-(r - CELL["R_i"]) / CELL["r0"]))
    mu = mu / CELL["P"]
    local = np.maximum((mu - mu_s) / b, 0.0)
    inertial, attempt = solve_inertial_number(
        mu, grid=grid, d=CELL["d"], mu_s=mu_s, A=A, b=b, I_i=0.5 * local[0], I_o=1e-10
    )  # fmt: skip
    assert attempt == 1
    assert np.all(inertial > 0) and inertial.min() < 1e-100
    lengths = relaxation_lengths(mu, mu_s=mu_s, A=A, d=CELL["d"])
    settled = (r - r[0] > 10 * lengths[0]) & (mu > mu_s + 0.02)
    assert settled.sum() >= 5
    np.testing.assert_allclose(inertial[settled], local[settled], rtol=2e-3)

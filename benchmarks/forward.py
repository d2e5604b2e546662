"""Forward model: grid convergence, accuracy sweep, and solve time against scipy solve_bvp.

Then the local rheology at its flow front: the node speeds' interpolation against the
exact quadrature the kernel and the simulator use.

Run: python3 -m uv run python benchmarks/forward.py
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_physics import independent_bvp, log_speed_error, rings, sweep_cases  # noqa: E402

from bayes_rheo.forward import physics as ph  # noqa: E402
from bayes_rheo.forward.grid import Grid  # noqa: E402
from bayes_rheo.forward.numerov import solve_tridiagonal  # noqa: E402

CASE = dict(
    R_i=0.1,
    R_o=0.27,
    d=0.0085,
    rho=1140.0,
    P=1e4,
    S0=2729.0,
    tau0=300.0,
    r0=0.0255,
    mu_s=0.24,
    A=0.28,
    b=1.1,
    g_i=0.0647,
    g_o=6.5e-6,
)


def median_time(fn, repeat=7, number=20):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t) / number)
    return float(np.median(times))


def main():
    r = rings(CASE["R_i"], CASE["R_o"], CASE["d"])
    ref = ph.speed_profile(r, grid=Grid.make(0.1, 0.27, 16000), **CASE)
    keep = ref >= 1e-6 * ref.max()
    default = Grid.default(0.1, 0.27, CASE["d"])
    print(
        f"Grid convergence, acrylic ellipse 10 kPa truth ({keep.sum()} rings with v >= 1e-6 max)"
    )
    print(
        f"{'N':>6} {'h/d':>7} {'max|dlog v|':>12} {'order':>6} "
        f"{'numpy solve [us]':>17} {'tridiag only [us]':>18}"
    )
    prev = None
    for n in [40, 80, 160, default.n, 640, 1280]:
        grid = Grid.make(0.1, 0.27, n)
        v = ph.speed_profile(r, grid=grid, **CASE)
        err = np.max(np.abs(np.log(v[keep] / ref[keep])))
        order = "" if prev is None else f"{np.log(prev[1] / err) / np.log(n / prev[0]):.2f}"
        t = median_time(lambda grid=grid: ph.speed_profile(r, grid=grid, **CASE))
        sol = ph.solve_flow(grid=grid, **CASE)
        lower = np.ones(n + 1)
        upper = np.ones(n + 1)
        diag = -2.5 * np.ones(n + 1)
        rhs = sol.g
        system = (lower, diag, upper, rhs)
        tt = median_time(lambda system=system: solve_tridiagonal(*system), number=200)
        mark = "  <- default" if n == default.n else ""
        print(
            f"{n:>6} {grid.h * (0.17) / CASE['d']:>7.3f} {err:>12.2e} {order:>6} {t * 1e6:>17.0f} {tt * 1e6:>18.1f}{mark}"
        )
        prev = (n, err)

    errors = [log_speed_error(p) for p in sweep_cases(400, seed=11)]
    print(
        f"\nSweep, 400 random cases (mu_s 0.15-0.35, A 0.1-0.6, b 0.5-2, mu(R_i)/mu_s 0.9-1.1,"
        f" 4 cells, Dirichlet and zero-flux): worst {max(errors):.2e}, 99% {np.quantile(errors, 0.99):.2e},"
        f" median {np.median(errors):.2e}"
    )

    from reference.graph import compile_speed_profile

    f = compile_speed_profile(r, R_i=0.1, R_o=0.27, d=CASE["d"], rho=CASE["rho"])
    f.trust_input = True
    args = [np.float64(CASE[k]) for k in ("P", "S0", "tau0", "r0", "mu_s", "A", "b", "g_i", "g_o")]
    t_compiled = median_time(lambda: f(*args), number=500)
    t_ours = median_time(lambda: ph.speed_profile(r, **CASE))
    t_bvp = median_time(lambda: independent_bvp(CASE, r), repeat=5, number=1)
    v_bvp = independent_bvp(CASE, r)
    v = ph.speed_profile(r, **CASE)
    print(
        f"\nDefault forward solve, compiled PyTensor/numba graph (N = {default.n}): "
        f"{t_compiled * 1e6:.1f} us; scipy solve_bvp is {t_bvp / t_compiled:.0f}x slower"
    )
    print(
        f"Default forward solve (numpy, N = {default.n}): {t_ours * 1e6:.0f} us;"
        f" scipy solve_bvp (tol 1e-6): {t_bvp * 1e3:.1f} ms; ratio {t_bvp / t_ours:.0f}x;"
        f" max |dlog v| between them {np.max(np.abs(np.log(v[keep] / v_bvp[keep]))):.1e}"
    )


def local_front():
    """The local law's speed at rings just short of its flow front: nodes against exact.

    The flowing design's cell and grain (``data/flowing.toml``), nylon circles at 5 kPa and
    wall ratio 1.35, with basal friction. ``v`` at a ring a fraction of a default cell
    short of the front, from the node speeds and their Hermite interpolation (the scheme
    the cooperative model uses) at 8 (the specs' ``solver.cells_per_grain``), 16 and 64
    (the simulator's) cells a grain, and from the fused kernel's local mode at 8 and 16,
    against :func:`bayes_rheo.forward.physics.local_angular_velocity`.
    """
    from scipy.optimize import brentq

    from bayes_rheo.forward import kernel as K
    from bayes_rheo.forward.speed import HermiteInterpolator, angular_velocity

    cell = dict(R_i=0.08, R_o=0.20, d=0.006, rho=1150.0)
    flow = dict(P=5000.0, S0=1620.0, tau0=100.0, r0=0.018, mu_s=0.24, b=1.6)
    stress = dict(R_i=cell["R_i"], S0=flow["S0"], tau0=flow["tau0"], r0=flow["r0"])
    T = ph.microscopic_time(cell["d"], cell["rho"], flow["P"])
    front = brentq(lambda x: ph.shear_stress(x, **stress) / flow["P"] - flow["mu_s"], 0.08, 0.2)
    n16 = Grid.default(cell["R_i"], cell["R_o"], cell["d"]).n
    short = np.array([3.0, 1.0, 0.3, 0.1, 0.01])  # default cells short of the front
    x = front - short * (cell["R_o"] - cell["R_i"]) / n16
    exact = x * ph.local_angular_velocity(
        x, R_o=cell["R_o"], P=flow["P"], mu_s=flow["mu_s"], b=flow["b"], T=T, **stress
    )
    print(f"\nLocal law at its flow front ({(front - cell['R_i']) / cell['d']:.3f} d from the "
          f"inner wall): v / exact at rings short of it, in cells of 16 a grain")  # fmt: skip
    print(f"{'cells short':>12} " + " ".join(f"{c:>9g}" for c in short))
    for per_grain in (8, 16, 64):
        grid = Grid.default(cell["R_i"], cell["R_o"], cell["d"], per_grain)
        mu = ph.shear_stress(grid.r, **stress) / flow["P"]
        gd = mu * ph.local_fluidity(mu, mu_s=flow["mu_s"], b=flow["b"], T=T)
        v = HermiteInterpolator(grid, x)(grid.r * angular_velocity(gd, grid=grid), gd, grid=grid)
        print(f"{f'nodes, {per_grain}/d':>12} " + " ".join(f"{q:>9.4f}" for q in v / exact))
    theta = np.array([{**flow, "A": 0.0, "g_i": 0.0, "g_o": 0.0, "nu": 0.5}[k] for k in K.PARAMS])
    for per_grain in (8, 16):
        n = Grid.default(cell["R_i"], cell["R_o"], cell["d"], per_grain).n
        layout = K.layout(**cell, n=n, inner="dirichlet", outer="dirichlet", rheology="local")
        logv, _ = K.log_speed_batch(theta[None], layout[None], np.array([0, x.size]), x)
        ratio = np.exp(logv) / exact
        print(f"{f'kernel, {per_grain}/d':>12} " + " ".join(f"{q:>9.6f}" for q in ratio))


if __name__ == "__main__":
    main()
    local_front()

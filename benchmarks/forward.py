"""Forward model: grid convergence, accuracy sweep, and solve time against scipy solve_bvp.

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


if __name__ == "__main__":
    main()

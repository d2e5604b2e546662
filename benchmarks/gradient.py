"""The gradient model's forward solve: grid convergence, the independent solver, the
relaxation lengths, the Jacobian and the cost, as BENCHMARKS.md quotes them; then the
fused kernel's gradient rheology against that solve, and its cost against the
cooperative rheology's in the same kernel.

Run: python3 -m uv run python benchmarks/gradient.py
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_gradient import (  # noqa: E402
    CASES,
    CELL,
    RHEOLOGY,
    _independent,
    _kernel_inputs,
    _measured_length,
)

from bayes_rheo.forward import kernel  # noqa: E402
from bayes_rheo.forward.gradient import (  # noqa: E402
    JACOBIAN_PARAMS,
    log_speed_jacobian,
    solve_gradient_flow,
)

RINGS = CELL["R_i"] + CELL["d"] * (0.5 + np.arange(30))


def speeds(case, cells_per_grain=32, **extra):
    """v at the rings, the solve at ``cells_per_grain`` intervals per grain."""
    sol = solve_gradient_flow(
        **CELL, **RHEOLOGY, **case, I_o=1e-12, cells_per_grain=cells_per_grain, **extra
    )
    return sol.speed_at(RINGS)


def main():
    print("self-convergence: max |d log v| at the rings with v > 1e-9 m/s, against 256 per grain")
    print(f"{'case':<13}" + "".join(f"{n:>10}" for n in (8, 16, 32, 64)))
    for name, case in CASES.items():
        ref = speeds(case, 256)
        keep = ref > 1e-9
        errs = [np.max(np.abs(np.log(speeds(case, n)[keep] / ref[keep]))) for n in (8, 16, 32, 64)]
        print(f"{name:<13}" + "".join(f"{e:>10.1e}" for e in errs))

    print("\nagainst scipy solve_bvp (tol 1e-6), 32 per grain: max |d log v|")
    for name, case in CASES.items():
        v = speeds(case)
        keep = v > 1e-9
        print(
            f"  {name:<13}{np.max(np.abs(np.log(v[keep]) - _independent(case, RINGS[keep]))):.1e}"
        )

    print("\nrelaxation length measured / predicted, at |mu - mu_s|:")
    gaps = (1e-3, 3e-3, 1e-2, 3e-2, 1e-1)
    print(f"{'':<8}" + "".join(f"{g:>9.0e}" for g in gaps))
    for below in (True, False):
        ratios = [_measured_length(0.25 - g if below else 0.25 + g, below=below) for g in gaps]
        print(f"{'below' if below else 'above':<8}" + "".join(f"{x:>9.4f}" for x in ratios))

    print("\nJacobian against central differences (elasticities), worst over 12 rings x 9 params")
    r = RINGS[:12]
    for name, case in CASES.items():
        flow = {**CELL, **RHEOLOGY, **case, "I_o": 1e-12, "tol": 1e-14}
        _, jac = log_speed_jacobian(r, **flow)
        worst = 0.0
        for j, p in enumerate(JACOBIAN_PARAMS):
            step = 1e-6 * flow[p]
            up = np.log(solve_gradient_flow(**{**flow, p: flow[p] + step}).speed_at(r))
            down = np.log(solve_gradient_flow(**{**flow, p: flow[p] - step}).speed_at(r))
            numeric = flow[p] * (up - down) / (2 * step)
            worst = max(
                worst,
                np.max(np.abs(flow[p] * jac[:, j] - numeric)) / (np.max(np.abs(numeric)) + 1),
            )
        print(f"  {name:<13}{worst:.1e}")

    print("\none solve at 32 per grain, median of 20 [ms]; and with the Jacobian")
    for name, case in CASES.items():
        flow = {**CELL, **RHEOLOGY, **case, "I_o": 1e-12}
        solve, jacobian = [], []
        for _ in range(20):
            t = time.perf_counter()
            solve_gradient_flow(**flow)
            solve.append(time.perf_counter() - t)
            t = time.perf_counter()
            log_speed_jacobian(RINGS[:12], **flow)
            jacobian.append(time.perf_counter() - t)
        print(
            f"  {name:<13}{1e3 * statistics.median(solve):6.2f} {1e3 * statistics.median(jacobian):6.2f}"
        )

    print("\nfused kernel (16 per grain, models/gradient.toml's grid), 12 rings: |log v - numpy")
    print("solve|, worst")
    print("Jacobian error (elasticities, against its own central differences), median of 200")
    print("calls [ms] of the gradient and the cooperative rheology on the same inputs, ratio")
    for name in CASES:
        params, layout, offsets, r, grid, row = _kernel_inputs(name, cells=16)
        log_v, jac = kernel.log_speed_batch(params, layout, offsets, r)
        T = CELL["d"] / np.sqrt(CELL["P"] / CELL["rho"])
        mu_o = (row["S0"] * (CELL["R_i"] / CELL["R_o"]) ** 2 + CELL["tau0"] * (
            1 - np.exp(-(CELL["R_o"] - CELL["R_i"]) / CELL["r0"])
        )) / CELL["P"]  # fmt: skip
        ref = solve_gradient_flow(
            **CELL, **RHEOLOGY, S0=row["S0"], I_i=CASES[name]["I_i"],
            I_o=row["g_o"] * mu_o * T, grid=grid,
        )  # fmt: skip
        gap = np.max(np.abs(log_v - np.log(ref.speed_at(r))))
        worst = 0.0
        for j in range(kernel.NPAR - 1):
            step = 1e-6 * params[0, j]
            up, down = params.copy(), params.copy()
            up[0, j] += step
            down[0, j] -= step
            numeric = (
                params[0, j]
                * (
                    kernel.log_speed_batch(up, layout, offsets, r)[0]
                    - kernel.log_speed_batch(down, layout, offsets, r)[0]
                )
                / (2 * step)
            )
            err = np.max(np.abs(params[0, j] * jac[:, j] - numeric)) / (
                np.max(np.abs(numeric)) + 1
            )
            worst = max(worst, err)
        cooperative = layout.copy()
        cooperative[0, 7] = kernel.COOPERATIVE
        times = {}
        for label, lay in (("gradient", layout), ("cooperative", cooperative)):
            runs = []
            for _ in range(200):
                t = time.perf_counter()
                kernel.log_speed_batch(params, lay, offsets, r)
                runs.append(time.perf_counter() - t)
            times[label] = statistics.median(runs)
        print(
            f"  {name:<13}{gap:9.1e}{worst:9.1e}{1e3 * times['gradient']:8.3f}"
            f"{1e3 * times['cooperative']:8.3f}{times['gradient'] / times['cooperative']:7.1f}x"
        )


if __name__ == "__main__":
    main()

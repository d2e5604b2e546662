"""Where a fit's time goes: the fused kernel against the old graph, and the default fit.

Run: python3 -m uv run python benchmarks/fit_speed.py [--no-per-dataset] [--conditioning]
     [--geometry] [--fit] [--draws N] [--tune N]

1. Per dataset, logp + gradient of the one-dataset model through nutpie's compiled C
   function: with the fused kernel (the default) and with the reference PyTensor graph
   (tests/reference: build_model(log_speed=graph_log_speed)), beside the bare compiled tridiagonal solve of the
   same grid (a PyTensor function) and the kernel alone; medians of 7 repeats, all in
   this run. Also the compile time of both one-dataset models.
2. With --conditioning, the posterior's curvature at the mode of the eight-dataset
   model: L-BFGS stopped at 500 iterations against optimise_start (L-BFGS to
   convergence, then Newton), the eigenvalue range of -H, its diagonal per variable,
   and the condition number left after an exact diagonal scaling.
3. With --geometry, the posterior away from the mode (eight datasets, --draws/--tune
   per chain, default 300/300 here): the sampler run in coordinates whitened by the
   dense Laplace approximation at the mode (x = mode + L y, L L^T = (-H)^-1, through a
   numba C wrapper of nutpie's log density), its leapfrog steps per draw; the
   eigenvalues of the posterior covariance of y (all 1 if the Laplace approximation
   held); and the local curvature at posterior draws, in units of each coordinate's
   posterior sd, with the parameters of its stiffest directions. A constant mass
   matrix can only help as far as these agree.
4. With --fit, the default fit of the eight bundled datasets (4 chains): wall time,
   compile, mode, sampling, post-processing, leapfrog steps per draw in each warm-up
   window of 100 draws and after warm-up, bulk ESS, R-hat, divergences.
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse
import sys
import time
from pathlib import Path

import arviz as az
import numpy as np
import nutpie
import pytensor
import pytensor.tensor as pt

from bayes_rheo.forward import kernel
from bayes_rheo.forward.grid import Grid
from bayes_rheo.inference.fit import _native_logp, fit
from bayes_rheo.inference.model import build_model, initial_values, kernel_log_speed
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.spec import load_spec
from bayes_rheo.problem import resolve

# isort: split
# the reference PyTensor graph and its tridiagonal-solve Op live with the tests
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from reference.graph import graph_log_speed  # noqa: E402
from reference.tridiagonal import tridiagonal_solve  # noqa: E402


def median_time(fn, repeat=7, number=300):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t) / number)
    return float(np.median(times))


def per_dataset(datasets, spec):
    print("1. logp + gradient per dataset (medians, us; one-dataset models)")
    print(
        f"{'dataset':24s} {'N':>4s} {'kernel model':>13s} {'graph model':>12s} {'bare solve':>11s} "
        f"{'kernel alone':>13s} {'model/solve':>12s} {'compile k/g [s]':>16s}"
    )
    for ds in datasets:
        row = {}
        for forward in ("kernel", "graph"):
            t = time.perf_counter()
            log_speed = {"kernel": kernel_log_speed, "graph": graph_log_speed}[forward]
            m = build_model(resolve([ds], spec), log_speed=log_speed)
            c = nutpie.compile_pymc_model(
                m, initial_points=initial_values(resolve([ds], spec)), jitter_rvs=set()
            )
            row[f"compile_{forward}"] = time.perf_counter() - t
            f = _native_logp(c)
            x = np.asarray(c.initial_point_func(0), dtype=float)
            f(x)
            row[forward] = median_time(lambda f=f, x=x: f(x))
        n = Grid.default(ds.R_i, ds.R_o, ds.d, spec.solver.cells_per_grain).n + 1
        vecs = [pt.dvector(k) for k in "ldur"]
        solve = pytensor.function(vecs, tridiagonal_solve(*vecs), mode="NUMBA")
        solve.trust_input = True
        rng = np.random.default_rng(0)
        args = [
            rng.uniform(0.5, 1, n),
            -rng.uniform(2.5, 3, n),
            rng.uniform(0.5, 1, n),
            rng.normal(size=n),
        ]
        row["solve"] = median_time(lambda s=solve, a=args: s(*a), number=2000)
        layout, offsets, r = resolve([ds], spec).kernel_inputs()
        params = np.array([[ds.truth[k] for k in kernel.PARAMS]])
        row["alone"] = median_time(
            lambda p=params, lay=layout, o=offsets, r=r: kernel.log_speed_batch(p, lay, o, r),
            number=2000,
        )
        print(
            f"{ds.name:24s} {n - 1:4d} {row['kernel'] * 1e6:13.1f} {row['graph'] * 1e6:12.1f} "
            f"{row['solve'] * 1e6:11.1f} {row['alone'] * 1e6:13.1f} {row['kernel'] / row['solve']:12.2f} "
            f"{row['compile_kernel']:7.1f} / {row['compile_graph']:5.1f}",
            flush=True,
        )


def conditioning(datasets, spec):
    from scipy.optimize import minimize

    from bayes_rheo.inference.fit import hessian, optimise_start

    model = build_model(resolve(datasets, spec))
    compiled = nutpie.compile_pymc_model(
        model, initial_points=initial_values(resolve(datasets, spec)), jitter_rvs=set()
    )
    f = _native_logp(compiled)
    x0 = np.asarray(compiled.initial_point_func(0), dtype=float)

    def objective(x):
        logp, grad = f(x)
        return (1e30, np.zeros_like(x)) if not np.isfinite(logp) else (-logp, -grad)

    short = minimize(objective, x0, jac=True, method="L-BFGS-B", options={"maxiter": 500})
    print("2. curvature at the mode, eight bundled datasets")
    print(
        f"   L-BFGS, 500 iterations: log density {-short.fun:.1f}, largest gradient "
        f"{np.abs(short.jac).max():.3g} ({short.message})"
    )
    x, info = optimise_start(compiled)
    print(
        f"   optimise_start: log density {info['logp']:.1f}, largest gradient "
        f"{info['grad_max']:.2g}, {info['time_s']:.1f} s ({info['message']})"
    )
    H = -hessian(f, x)
    lam = np.linalg.eigvalsh(H)
    print(
        f"   eigenvalues of -H: {lam.min():.3g} to {lam.max():.3g} (condition {lam.max() / lam.min():.2g})"
    )
    diag = np.diag(H)
    names, slices, _ = compiled.shape_info
    for name, where in zip(names, slices, strict=True):
        part = diag[where]
        if part.size:
            print(f"     {name:32s} diagonal {part.min():10.3g} .. {part.max():10.3g}")
    scale = 1 / np.sqrt(diag)
    scaled = np.linalg.eigvalsh(H * scale[:, None] * scale[None, :])
    print(
        f"   after exact diagonal scaling: eigenvalues {scaled.min():.3g} to {scaled.max():.3g}, "
        f"condition {scaled.max() / scaled.min():.3g}, sqrt {np.sqrt(scaled.max() / scaled.min()):.0f}; "
        f"{int(np.sum(scaled < 1e-3))} below 1e-3"
    )


def _whitened(compiled, mode, L):
    """nutpie's compiled model sampled in y, x = mode + L y (C wrappers, no recompiling)."""
    import dataclasses

    import numba

    n = compiled.n_dim
    inner_logp = compiled.compiled_logp_func.ctypes
    inner_expand = compiled.compiled_expand_func.ctypes
    mode, L = np.ascontiguousarray(mode), np.ascontiguousarray(L)
    double_p = numba.types.CPointer(numba.types.double)
    u64, i64 = numba.types.uint64, numba.types.int64

    @numba.njit
    def to_x(y):
        return mode + L @ y

    @numba.cfunc(i64(u64, double_p, double_p, double_p, numba.types.voidptr))
    def logp(dim, y_, grad_, logp_, user_data):
        x = to_x(numba.carray(y_, (n,)))
        gx = np.empty(n)
        rc = inner_logp(dim, x.ctypes, gx.ctypes, logp_, user_data)
        numba.carray(grad_, (n,))[:] = L.T @ gx
        return rc

    @numba.cfunc(i64(u64, u64, double_p, double_p, numba.types.voidptr))
    def expand(dim, n_expanded, y_, out_, user_data):
        x = to_x(numba.carray(y_, (n,)))
        return inner_expand(dim, n_expanded, x.ctypes, out_, user_data)

    return dataclasses.replace(
        compiled,
        compiled_logp_func=logp,
        compiled_expand_func=expand,
        initial_point_func=lambda seed: np.random.default_rng(seed).standard_normal(n),
    )


def geometry(datasets, spec, args):
    from bayes_rheo.inference.fit import UNSTORED, hessian, optimise_start

    draws, tune = min(args.draws, 300), min(args.tune, 300)
    model = build_model(resolve(datasets, spec))
    keep = [v.name for v in model.free_RVs + model.deterministics if v.name not in UNSTORED]
    compiled = nutpie.compile_pymc_model(
        model,
        initial_points=initial_values(resolve(datasets, spec)),
        jitter_rvs=set(),
        var_names=keep,
    )
    f = _native_logp(compiled)
    mode, info = optimise_start(compiled)
    lam, vec = np.linalg.eigh(-info["hessian"])
    L = vec / np.sqrt(np.maximum(lam, 1.0))
    white = _whitened(compiled, mode, L)
    dt = nutpie.sample(
        white,
        draws=draws,
        tune=tune,
        chains=4,
        cores=2,
        seed=1,
        progress_bar=False,
        target_accept=spec.sampler.target_accept,
        adaptation=spec.sampler.adaptation,
        store_unconstrained=True,
    )
    ss = dt["sample_stats"]
    print(f"3. geometry away from the mode (4 chains x ({tune} + {draws}), eight datasets)")
    print(
        f"   sampled in Laplace-whitened coordinates: {float(ss['n_steps'].mean()):.0f} "
        f"leapfrog steps per draw, step size {float(ss['step_size'].mean()):.3f}, "
        f"{int(ss['diverging'].sum())} divergences"
    )
    # the unconstrained draws x, in the compiled model's order: transformed values from
    # the unconstrained group, untransformed ones from the posterior
    names, slices, shapes = compiled.shape_info
    columns, labels = [], []
    for name, shape in zip(names, shapes, strict=False):
        if len(labels) >= compiled.n_dim:
            break
        group = (
            dt["unconstrained_posterior"]
            if name in dt["unconstrained_posterior"]
            else dt["posterior"]
        )
        values = group[name].to_numpy()
        columns.append(values.reshape(values.shape[0] * values.shape[1], -1))
        labels += [f"{name}[{i}]" for i in range(int(np.prod(shape)))] if len(shape) else [name]
    X = np.concatenate(columns, axis=1)
    Y = np.linalg.solve(L, (X - mode).T).T
    cov = np.linalg.eigvalsh(np.cov(Y.T))
    print(
        f"   posterior covariance of y: eigenvalues {cov.min():.2g} to {cov.max():.3g} "
        f"(1 to 1 if the Laplace approximation held); mean {np.linalg.norm(Y.mean(0)):.1f} "
        "from the mode"
    )
    sd = X.std(axis=0)
    for k in np.random.default_rng(1).choice(len(X), 5, replace=False):
        e, U = np.linalg.eigh(-hessian(f, X[k]) * sd[:, None] * sd[None, :])
        top = np.argsort(-np.abs(U[:, -1]))[:5]
        print(
            f"   draw {k:4d}: curvature {e[0]:6.1f} .. {e[-1]:6.0f} (posterior sd units); "
            "stiffest along " + ", ".join(f"{labels[j]} {U[j, -1]:+.2f}" for j in top)
        )


def default_fit(datasets, spec, args):
    t = time.perf_counter()
    dt = fit(
        datasets,
        spec,
        draws=args.draws,
        tune=args.tune,
        chains=4,
        seed=1,
        progress="phases",
        posterior_predictive=True,
        save_warmup=True,
    )
    wall = time.perf_counter() - t
    ss = dt["sample_stats"]
    a = ss.attrs
    print("4. default fit of the eight bundled datasets")
    print(
        f"   wall {wall:.1f} s = compile {a['compile_time_s']:.1f} s + mode {a['start_time_s']:.1f} s "
        f"+ sampling {float(dt['posterior'].attrs['sampling_time']):.1f} s + post-processing "
        f"{a['postprocess_time_s']:.1f} s"
    )
    warm = dt["warmup_sample_stats"]["n_steps"].values  # (chain, draw)
    windows = [f"{warm[:, i : i + 100].mean():.0f}" for i in range(0, warm.shape[1], 100)]
    print(f"   leapfrog steps per draw, warm-up windows of 100: {' '.join(windows)}")
    print(
        f"   after warm-up: {float(ss['n_steps'].mean()):.0f} (max tree depth reached in "
        f"{float((ss['n_steps'] >= 1023).mean()) * 100:.1f}% of draws)"
    )
    s = az.summary(dt, var_names=["mu_s", "A", "b"])
    print(
        f"   R-hat max {s['r_hat'].max():.3f}, bulk ESS min {s['ess_bulk'].min():.0f}, "
        f"divergences {int(ss['diverging'].sum())}"
    )
    print(s.to_string())


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--fit", action="store_true")
    parser.add_argument("--conditioning", action="store_true")
    parser.add_argument("--geometry", action="store_true")
    parser.add_argument("--no-per-dataset", action="store_true")
    parser.add_argument("--draws", type=int, default=1000)
    parser.add_argument("--tune", type=int, default=1000)
    args = parser.parse_args()
    spec = load_spec()
    datasets = load_datasets([BUNDLED_DATA])
    if not args.no_per_dataset:
        chosen = ("acrylic-ellipse-10kPa", "vi3-7.5kPa", "vi4-0.58kPa")
        per_dataset([ds for ds in datasets if ds.name in chosen], spec)
    if args.conditioning:
        conditioning(datasets, spec)
    if args.geometry:
        geometry(datasets, spec, args)
    if args.fit:
        default_fit(datasets, spec, args)


if __name__ == "__main__":
    main()

"""Inference cost: logp+gradient per dataset, a two-dataset fit, and the black-box alternative.

Run: python3 -m uv run python benchmarks/inference.py [--quick]

1. logp + gradient of one dataset's model at the default resolution, beside the bare
   compiled tridiagonal solve of the same size, in the same run (medians).
2. The acrylic-ellipse two-dataset fit, 4 chains x 1000 draws after 1000 tuning, wall
   time including compilation, R-hat, bulk ESS, divergences.
3. What a user would otherwise write: scipy solve_bvp wrapped in an Op without a
   gradient, sampled with DEMetropolisZ on the same data; ESS per second for mu_s, A,
   b and the ratio to NUTS.
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import sys
import time
import warnings
from pathlib import Path

import arviz as az
import numpy as np
import pymc as pm
import pytensor
import pytensor.tensor as pt
from pytensor.graph.basic import Apply
from pytensor.graph.op import Op
from scipy.integrate import solve_bvp

from bayes_rheo.forward import physics as ph
from bayes_rheo.forward.grid import Grid
from bayes_rheo.inference.fit import fit
from bayes_rheo.inference.model import build_model
from bayes_rheo.inference.ops import LogSpeedBatch
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.spec import load_spec
from bayes_rheo.problem import resolve

# isort: split
# the reference PyTensor graph and its tridiagonal-solve Op live with the tests
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from reference.tridiagonal import tridiagonal_solve  # noqa: E402

QUICK = "--quick" in sys.argv
NAMES = [BUNDLED_DATA / "acrylic-ellipse-10kPa", BUNDLED_DATA / "acrylic-ellipse-7.5kPa"]


def median_time(fn, repeat=7, number=200):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t) / number)
    return float(np.median(times))


def per_dataset_cost(datasets, spec):
    m = build_model(resolve(datasets[:1], spec))
    logp_dlogp = m.logp_dlogp_function(ravel_inputs=True, mode="NUMBA")
    logp_dlogp.trust_input = True
    x = np.concatenate([np.ravel(v) for v in m.initial_point().values()])
    logp_dlogp._pytensor_function.trust_input = True
    t_model = median_time(lambda: logp_dlogp._pytensor_function(x))
    n = Grid.default(datasets[0].R_i, datasets[0].R_o, datasets[0].d).n + 1
    vecs = [pt.dvector(k) for k in "ldur"]
    f = pytensor.function(vecs, tridiagonal_solve(*vecs), mode="NUMBA")
    f.trust_input = True
    rng = np.random.default_rng(0)
    args = [
        rng.uniform(0.5, 1, n),
        -rng.uniform(2.5, 3, n),
        rng.uniform(0.5, 1, n),
        rng.normal(size=n),
    ]
    t_solve = median_time(lambda: f(*args), number=2000)
    print(
        f"1. logp+grad, one dataset (N = {n - 1}): {t_model * 1e6:.0f} us; bare compiled "
        f"tridiagonal solve of the same size: {t_solve * 1e6:.1f} us; ratio {t_model / t_solve:.0f}x"
    )


def summarize(dt, label, wall):
    s = az.summary(dt, var_names=["mu_s", "A", "b"])
    ess = s["ess_bulk"].to_numpy(dtype=float)
    print(
        f"   {label}: wall {wall:.1f} s, R-hat max {s['r_hat'].max():.3f}, bulk ESS "
        + ", ".join(f"{k.split('[')[0]} {e:.0f}" for k, e in zip(s.index, ess, strict=True))
        + (
            f", divergences {int(dt['sample_stats']['diverging'].sum())}"
            if "diverging" in dt["sample_stats"]
            else ""
        )
    )
    return ess / wall


def nuts_fit(datasets, spec):
    draws, tune = (200, 300) if QUICK else (1000, 1000)
    t = time.perf_counter()
    dt = fit(
        datasets,
        spec,
        draws=draws,
        tune=tune,
        chains=4,
        seed=1,
        progress="phases",
        posterior_predictive=False,
    )
    wall = time.perf_counter() - t
    print(f"2. Two-dataset fit, 4 chains x {draws} draws after {tune} tuning")
    return summarize(dt, "NUTS (nutpie, low-rank mass matrix)", wall)


class BVPLogSpeed(Op):
    """log v at the likelihood's rings by scipy solve_bvp (tol 1e-3), no gradient."""

    def __init__(self, ds, r):
        self.ds = ds
        self.r = r

    def make_node(self, *params):
        params = [pt.as_tensor_variable(p).astype("float64") for p in params]
        return Apply(self, params, [pt.dvector()])

    def perform(self, node, inputs, outputs):
        P, S0, tau0, r0, mu_s, A, b, g_i, g_o = (float(x) for x in inputs)
        ds = self.ds
        T = ph.microscopic_time(ds.d, ds.rho, P)

        def rhs(r, y):
            mu = ph.shear_stress(r, R_i=ds.R_i, S0=S0, tau0=tau0, r0=r0) / P
            kappa = np.abs(mu - mu_s) / (A * ds.d) ** 2
            g_loc = ph.local_fluidity(mu, mu_s=mu_s, b=b, T=T)
            return np.vstack([y[1], kappa * (y[0] - g_loc) - y[1] / r, -2.0 * mu * y[0] / r])

        def bc(ya, yb):
            return np.array([ya[0] - g_i, yb[0] - g_o, yb[2]])

        r = np.linspace(ds.R_i, ds.R_o, 200)
        y0 = np.vstack([g_i * np.exp(-(r - ds.R_i) / 0.01), np.zeros_like(r), np.zeros_like(r)])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = solve_bvp(rhs, bc, r, y0, tol=1e-3, max_nodes=20000)
        v = self.r * sol.sol(self.r)[2] if sol.success else np.full(self.r.shape, np.nan)
        outputs[0][0] = np.log(np.maximum(v, 1e-300))


def black_box(datasets, spec):
    """The model with its forward solve replaced by solve_bvp Ops (the likelihood's one call)."""
    problem = resolve(datasets, spec)
    ops = [BVPLogSpeed(ds, r) for ds, r in zip(problem.datasets, problem.rings, strict=True)]
    used = []

    def bvp_log_speed(problem, params, rows):
        used.append(list(rows))
        return pt.concatenate(
            [ops[j](*(params[i, c] for c in range(9))) for i, j in enumerate(rows)]
        )

    m = build_model(problem, log_speed=bvp_log_speed)
    if not used or any(isinstance(op, LogSpeedBatch) for op in _ops_of(m)):
        raise RuntimeError(
            "the black-box model still holds the fused kernel: nothing was replaced"
        )
    draws, tune = (100, 100) if QUICK else (1000, 1000)
    t = time.perf_counter()
    with m:
        dt = pm.sample(
            draws=draws,
            tune=tune,
            chains=4,
            cores=2,
            step=pm.DEMetropolisZ(),
            random_seed=1,
            progress="phases",
            compute_convergence_checks=False,
        )
    wall = time.perf_counter() - t
    print(
        f"3. Black box: solve_bvp Op without gradient, DEMetropolisZ, 4 chains x {draws} after {tune}"
    )
    return summarize(dt, "DEMetropolisZ", wall)


def _ops_of(model):
    from pytensor.graph.traversal import ancestors

    outputs = [v for v in model.observed_RVs + model.potentials]
    return {v.owner.op for v in ancestors(outputs) if v.owner is not None}


def main():
    spec = load_spec()
    datasets = load_datasets(NAMES)
    per_dataset_cost(datasets, spec)
    nuts = nuts_fit(datasets, spec)
    bb = black_box(datasets, spec)
    print(
        "   ESS/s ratio NUTS / black box (mu_s, A, b): "
        + ", ".join(f"{r:.0f}x" for r in nuts / bb)
    )


if __name__ == "__main__":
    main()

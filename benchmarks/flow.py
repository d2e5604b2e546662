"""nutpie's normalizing-flow adaptation against the default low-rank mass matrix.

Run: python3 -m uv sync --group flow   (jax, flowjax, equinox: not installed by default)
     python3 -m uv run --group flow python benchmarks/flow.py [--posteriors flowing bundled]
     [--draws 1000] [--tune 1000] [--adaptations low_rank flow]

The flow adaptation needs the log density in JAX: the model is compiled with
``nutpie.compile_pymc_model(backend="jax", gradient_backend="jax")``, the likelihood
kernel entering as a host callback with its own Jacobian as the vector-Jacobian product
(:func:`register_jax`). Both adaptations run on that same JAX
model, so their gradients cost the same; the default numba fit is the first row, for
the cost of the JAX callback itself. Chains start as ``fit``'s do (Laplace draws at the
mode). Per run: leapfrog steps per draw after warm-up, bulk ESS per 1000 gradient
evaluations (warm-up included; the minimum over every type's mu_s, A, b), the wall time
the worst R-hat over mu_s, A, b and the group scales,
divergences. Before anything it checks the JAX log density and gradient against the
numba ones at three points.
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import nutpie
from geometry import SEEDS, posterior_data, statistics  # benchmarks/geometry.py
from pytensor.link.jax.dispatch import jax_funcify

from bayes_rheo.forward.kernel import log_speed_batch
from bayes_rheo.inference import fit as F
from bayes_rheo.inference.model import build_model, initial_values
from bayes_rheo.inference.ops import LogSpeedBatch
from bayes_rheo.io.spec import load_spec
from bayes_rheo.problem import resolve

jax.config.update("jax_enable_x64", True)


def register_jax() -> None:
    """Give the likelihood Op a JAX implementation: a host callback into the numba kernel.

    For graphs compiled to JAX (``nutpie.compile_pymc_model(backend="jax",
    gradient_backend="jax")``, which nutpie's normalizing-flow adaptation needs). The
    kernel runs on the host as in the numba backend, and its vector-Jacobian product is
    `LogSpeedBatch.pullback` written in JAX: the kernel's own Jacobian contracted with the cotangent of
    ``logv`` ring by ring and summed per dataset (``jac`` itself is not differentiable).
    """

    def host(params, layout, offsets, r_eval):
        return log_speed_batch(
            np.ascontiguousarray(params, dtype=np.float64),
            np.ascontiguousarray(layout, dtype=np.float64),
            np.ascontiguousarray(offsets, dtype=np.int64),
            np.ascontiguousarray(r_eval, dtype=np.float64),
        )

    @jax_funcify.register(LogSpeedBatch)
    def _jax_funcify_log_speed_batch(op, node=None, **kwargs):
        m = node.inputs[3].type.shape[0]
        shapes = (
            jax.ShapeDtypeStruct((m,), jnp.float64),
            jax.ShapeDtypeStruct((m, 9), jnp.float64),
        )

        @jax.custom_vjp
        def log_speed_batch_jax(params, layout, offsets, r_eval):
            return jax.pure_callback(
                host, shapes, params, layout, offsets, r_eval, vmap_method="sequential"
            )

        def forward(params, layout, offsets, r_eval):
            logv, jac = log_speed_batch_jax(params, layout, offsets, r_eval)
            return (logv, jac), (params.shape[0], offsets, jac)

        def backward(residuals, cotangents):
            n, offsets, jac = residuals
            g_logv, _ = cotangents
            ring_dataset = jnp.repeat(jnp.arange(n), jnp.diff(offsets), total_repeat_length=m)
            grad = jnp.zeros((n, 9), jac.dtype).at[ring_dataset].add(g_logv[:, None] * jac)
            return grad, None, None, None

        log_speed_batch_jax.defvjp(forward, backward)
        return log_speed_batch_jax


def jax_model(datasets, spec):
    """The default model compiled to JAX (logp and its gradient by JAX)."""
    register_jax()
    model = build_model(resolve(datasets, spec))
    keep = [v.name for v in model.free_RVs + model.deterministics if v.name not in F.UNSTORED]
    with F.exact_arithmetic():
        return nutpie.compile_pymc_model(
            model, backend="jax", gradient_backend="jax",
            initial_points=initial_values(resolve(datasets, spec)), jitter_rvs=set(), var_names=keep,
        )  # fmt: skip


def order(native, compiled_jax) -> np.ndarray:
    """``perm`` with ``x_jax = x_native[perm]`` (the two compilations order variables apart)."""
    by_name = {v.name: v for v in compiled_jax._variables}
    perm = np.full(native.n_dim, -1)
    for name, sl in zip(*native.shape_info[:2], strict=True):
        if sl.start < sl.stop <= native.n_dim:
            v = by_name[name]
            perm[v.start_idx : v.end_idx] = np.arange(sl.start, sl.stop)
    assert (perm >= 0).all()
    return perm


def starts(native, perm):
    """The numba model's chain starts (Laplace draws at the mode), in the JAX model's order."""
    start = native.initial_point_func
    return lambda seed: np.asarray(start(seed))[perm]


def check(native, compiled_jax, perm) -> float:
    """Largest relative difference of log density and gradient at three points."""
    lp_native = F._native_logp(native)
    f = compiled_jax._make_logp_func()
    worst = 0.0
    for seed in range(3):
        x = np.random.default_rng(seed).normal(0.0, 0.3, native.n_dim)
        (a, ga), (b, gb) = lp_native(x), f(x[perm], **compiled_jax._shared_data)
        worst = max(worst, abs(a - b) / abs(a), np.abs(ga[perm] - gb).max() / np.abs(ga).max())
    return worst


def row(m) -> str:
    """The table's cells of one fit's figures (:func:`geometry.statistics`)."""
    return (
        f"{m['steps']:.0f} | {m['ess_per_1000']:.2f} | {m['wall']:.0f} | {m['rhat']:.3f} | "
        f"{m['ess_bulk']:.0f} | {m['divergences']} |"
    )


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--posteriors", nargs="+", default=["flowing", "bundled"])
    parser.add_argument("--adaptations", nargs="+", default=["low_rank", "flow"])
    parser.add_argument("--draws", type=int, default=1000)
    parser.add_argument("--tune", type=int, default=1000)
    parser.add_argument("--no-native", action="store_true", help="skip the numba baseline")
    args = parser.parse_args()
    spec = load_spec()
    folder = Path(tempfile.mkdtemp())
    print(
        "| posterior | model, adaptation | steps per draw | bulk ESS per 1000 gradients | "
        "wall [s] | R-hat max | bulk ESS min | divergences |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name in args.posteriors:
        datasets = posterior_data(name, folder)
        seed = SEEDS[name]
        if not args.no_native:
            t = time.perf_counter()
            dt = F.fit(
                datasets, spec, draws=args.draws, tune=args.tune, chains=4, seed=seed,
                progress="quiet", posterior_predictive=False, save_warmup=True,
            )  # fmt: skip
            m = statistics(dt, time.perf_counter() - t)
            print(f"| {name} | numba, low_rank | {row(m)}", flush=True)
        _, native = F.compile_model(resolve(datasets, spec))
        native, _, _ = F._start_at_the_mode(native, F.Phases("quiet"))
        t = time.perf_counter()
        cj = jax_model(datasets, spec)
        compile_s = time.perf_counter() - t
        perm = order(native, cj)
        print(
            f"  ({name}: JAX compile {compile_s:.0f} s; JAX against numba log density and "
            f"gradient: {check(native, cj, perm):.1e} relative)",
            flush=True,
        )
        cj = dataclasses.replace(cj, _make_initial_points=starts(native, perm))
        for adaptation in args.adaptations:
            t = time.perf_counter()
            dt = nutpie.sample(
                cj, draws=args.draws, tune=args.tune, chains=4, cores=2, seed=seed,
                save_warmup=True, progress_bar=False, adaptation=adaptation,
                target_accept=spec.sampler.target_accept, maxdepth=spec.sampler.maxdepth,
            )  # fmt: skip
            m = statistics(F.with_group_scales(dt, spec, seed), time.perf_counter() - t)
            print(f"| {name} | JAX, {adaptation} | {row(m)}", flush=True)


if __name__ == "__main__":
    main()

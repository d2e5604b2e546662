"""Each inner-wall configuration's marginal likelihood from its own mode (Laplace).

    python3 -m uv run python benchmarks/wall_evidence.py DATASET ... [--spec SPEC]

For the walls the default's rule may call local (a wall stress and a shear rate that a
b the prior allows would put at its local fluidity), every assignment of ``local`` or
``latent`` to them is fitted to its mode (``optimise_start``: L-BFGS, then Newton) and
its log evidence approximated there:

    log Z = log p(y, x*) + n/2 log(2 pi) - 1/2 log det(-H(x*))

in the sampler's unconstrained coordinates, where the log density carries the
transforms' Jacobians, so the two configurations (which differ in their parameters)
are compared on the same footing. Printed per configuration: log Z, the log density at
the mode, the curvature's range, each type's b at the mode, and the configuration's
posterior probability under equal prior weights. Measures whether the evidence decides
each wall before the method is made a default (issue: the inner wall decided by the data).
"""

from __future__ import annotations

import argparse
import ctypes
import itertools
import time

import numpy as np

from bayes_rheo.inference.fit import compile_model, optimise_start
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.spec import DEFAULT_MODEL, load_spec
from bayes_rheo.problem import resolve


def expanded(compiled, x: np.ndarray) -> dict[str, np.ndarray]:
    """The stored variables at the unconstrained point ``x`` (nutpie's expand callback)."""
    double_p = ctypes.POINTER(ctypes.c_double)
    x = np.ascontiguousarray(x, dtype=float)
    out = np.empty(compiled.n_expanded)
    code = compiled.compiled_expand_func.ctypes(
        x.size, out.size, x.ctypes.data_as(double_p), out.ctypes.data_as(double_p),
        compiled.user_data.ctypes.data,
    )  # fmt: skip
    if code != 0:
        raise RuntimeError(f"expand failed ({code})")
    names, slices, shapes = compiled.shape_info
    return {n: out[s].reshape(sh) for n, s, sh in zip(names, slices, shapes, strict=True)}


def laplace_evidence(problem) -> dict:
    """The configuration's mode, its Laplace log evidence and b there."""
    start = time.perf_counter()
    _, compiled = compile_model(problem)
    compile_s = time.perf_counter() - start
    x, found = optimise_start(compiled)
    eig = np.linalg.eigvalsh(-found["hessian"])
    n = x.size
    log_z = found["logp"] + 0.5 * n * np.log(2 * np.pi) - 0.5 * np.sum(np.log(np.abs(eig)))
    values = expanded(compiled, x)
    return {
        "log_z": float(log_z),
        "logp": found["logp"],
        "grad_max": found["grad_max"],
        "curvature": (float(eig.min()), float(eig.max())),
        "b": dict(zip(problem.particles, np.atleast_1d(values["b"]), strict=True)),
        "compile_s": compile_s,
        "mode_s": found["time_s"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("datasets", nargs="+")
    parser.add_argument("--spec", default=str(DEFAULT_MODEL))
    args = parser.parse_args()
    spec = load_spec(args.spec)
    datasets = load_datasets(args.datasets)
    rule = resolve(datasets, spec)
    candidates = [w.dataset for w in rule.regimes if w.may_be_local]
    for w in rule.regimes:
        print(f"rule: {w.dataset}: {w.regime} ({w.reason})")
    if not candidates:
        print("no wall the rule may call local: nothing to weigh")
        return
    rows = []
    for choice in itertools.product(("local", "latent"), repeat=len(candidates)):
        walls = dict(zip(candidates, choice, strict=True))
        out = laplace_evidence(resolve(datasets, spec, walls=walls))
        rows.append((walls, out))
        b = ", ".join(f"{k} {v:.3g}" for k, v in out["b"].items())
        print(
            f"{' '.join(f'{k}={v}' for k, v in walls.items())}: log Z {out['log_z']:.2f}, "
            f"log p at mode {out['logp']:.2f} (grad {out['grad_max']:.1e}), curvature "
            f"{out['curvature'][0]:.3g}..{out['curvature'][1]:.3g}, b at mode: {b} "
            f"(compile {out['compile_s']:.0f} s, mode {out['mode_s']:.0f} s)",
            flush=True,
        )
    log_z = np.array([r[1]["log_z"] for r in rows])
    weight = np.exp(log_z - log_z.max())
    weight /= weight.sum()
    print("posterior probability of each configuration (equal prior weights):")
    for (walls, _), w in zip(rows, weight, strict=True):
        print(f"  {' '.join(f'{k}={v}' for k, v in walls.items())}: {w:.3g}")
    for name in candidates:
        p_local = sum(
            w for (walls, _), w in zip(rows, weight, strict=True) if walls[name] == "local"
        )
        print(f"P(local) {name}: {p_local:.3g}")


if __name__ == "__main__":
    main()

"""The log density along each latent inner wall's coordinates, through the posterior mode.

Run: python3 -m uv run python benchmarks/wall_slices.py [DATASET ...] [--spec SPEC]
     [--span 4] [--points 17]

Fits the model (the bundled data and the default spec unless given) to its mode
(``optimise_start``: L-BFGS, then Newton), then moves one coordinate at a time,
``g_i_d_over_U_z`` and ``wall_ratio_z`` of every latent wall, over +-``span`` of its
Laplace sd (the curvature at the mode along that coordinate alone), everything else
held at the mode, and prints the drop of the log density there. A Gaussian drops by
x^2 / 2 at x sds; a one-sided cliff shows as a flat side and a steep one.
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse

import numpy as np

from bayes_rheo.inference.fit import _native_logp, compile_model, optimise_start
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import shipped
from bayes_rheo.io.spec import load_spec
from bayes_rheo.problem import resolve


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("datasets", nargs="*")
    parser.add_argument("--spec", default=None)
    parser.add_argument("--span", type=float, default=4.0)
    parser.add_argument("--points", type=int, default=17)
    args = parser.parse_args()
    spec = load_spec(args.spec) if args.spec else load_spec()
    datasets = load_datasets(args.datasets or [shipped("data")])
    problem = resolve(datasets, spec)
    model, compiled = compile_model(problem)
    x, found = optimise_start(compiled)
    logp = _native_logp(compiled)
    H = found["hessian"]
    # the unconstrained vector: the model's value variables in order, each flattened
    offsets, at = {}, 0
    point = model.initial_point()
    for var in model.value_vars:
        size = int(np.size(point[var.name]))
        offsets[var.name] = (slice(at, at + size), np.shape(point[var.name]))
        at += size
    assert at == x.size, (at, x.size)
    latent = list(np.array(problem.names)[~problem.local])
    grid = np.linspace(-args.span, args.span, args.points)
    print(
        f"mode: log density {found['logp']:.2f}; the drop at {', '.join(f'{g:+.1f}' for g in grid[::2])} sd"
    )
    for name in ("g_i_d_over_U_z", "wall_ratio_z"):
        if name not in offsets:
            continue
        sl, _ = offsets[name]
        for k, ds in enumerate(latent):
            i = sl.start + k
            sd = 1.0 / np.sqrt(max(-H[i, i], 1e-12))
            drops = []
            for g in grid:
                y = x.copy()
                y[i] += g * sd
                drops.append(logp(y)[0] - found["logp"])
            drops = np.array(drops)
            line = " ".join(f"{d:8.2f}" for d in drops[::2])
            print(f"{name}[{ds}] (Laplace sd {sd:.3g}): {line}")
            print(
                f"{'':>{len(name) + len(ds) + 2}}  Gaussian: "
                + " ".join(f"{-0.5 * g * g:8.2f}" for g in grid[::2])
            )


if __name__ == "__main__":
    main()

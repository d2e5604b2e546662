"""What exact arithmetic costs: log density + gradient with and without fast-math.

Run: python3 -m uv run python benchmarks/fastmath.py [--rounds 3]

The default model of the eight bundled datasets is compiled by nutpie in fresh
processes, alternately under ``bayes_rheo.inference.fit.exact_arithmetic`` (how every fit
compiles) and with PyTensor's default fast-math flags (each variant in its own process:
two variants compiled in one process interfere). Each process times the log density and
gradient at the same 50 points (Laplace draws at the mode: where the chains start) and
saves its values; printed are the medians per variant, their ratio, and how far the two
variants' values differ.
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def child(variant: str, work: Path) -> None:
    import contextlib

    import pytensor

    from bayes_rheo.inference import fit as F
    from bayes_rheo.io.datasets import load_datasets
    from bayes_rheo.io.resources import BUNDLED_DATA
    from bayes_rheo.io.spec import load_spec
    from bayes_rheo.problem import resolve

    if variant == "fast":
        F.exact_arithmetic = contextlib.nullcontext  # PyTensor's default flags
    with pytensor.config.change_flags(numba__fastmath=True):
        t = time.perf_counter()
        _, compiled = F.compile_model(
            resolve(load_datasets([BUNDLED_DATA]), load_spec("cooperative"))
        )
        compile_s = time.perf_counter() - t
    f = F._native_logp(compiled)
    points_file = work / "points.npy"
    if not points_file.exists():
        x_map, found = F.optimise_start(compiled)
        start, _ = F.laplace_starts(x_map, found["hessian"])
        np.save(points_file, np.array([start(seed) for seed in range(50)]))
    points = np.load(points_file)
    rounds = []
    for _ in range(30):
        t = time.perf_counter()
        for x in points:
            f(x)
        rounds.append((time.perf_counter() - t) / len(points))
    values = np.array([[f(x)[0], *f(x)[1]] for x in points])
    np.save(work / f"values_{variant}.npy", values)
    print(json.dumps({"compile_s": compile_s, "us": float(np.median(rounds)) * 1e6}))


def main(rounds: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        got = {"exact": [], "fast": []}
        for _ in range(rounds):
            for variant in ("exact", "fast"):
                out = subprocess.run(
                    [sys.executable, __file__, "--child", variant, tmp],
                    capture_output=True, text=True, check=True,
                )  # fmt: skip
                got[variant].append(json.loads(out.stdout.splitlines()[-1]))
        a, b = np.load(work / "values_exact.npy"), np.load(work / "values_fast.npy")
    med = {k: np.median([r["us"] for r in v]) for k, v in got.items()}
    comp = {k: np.median([r["compile_s"] for r in v]) for k, v in got.items()}
    print(f"{rounds} process(es) per variant, each the median of 30 rounds x 50 points")
    print(
        f"log density + gradient, 8 datasets: exact {med['exact']:.1f} us, fast-math "
        f"{med['fast']:.1f} us, ratio {med['exact'] / med['fast']:.3f}"
    )
    print(
        f"compile (nutpie, caches warm after the first): exact {comp['exact']:.1f} s, "
        f"fast-math {comp['fast']:.1f} s"
    )
    finite = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    rel = np.abs(a - b)[finite] / np.maximum(np.abs(a[finite]), 1e-300)
    print(
        f"values at {finite.sum()} points: {int(np.sum(np.any(a != b, axis=1)))} differ; "
        f"relative difference of the log density up to {rel[:, 0].max():.1e}, of the "
        f"gradient components median {np.median(rel[:, 1:]):.1e}"
    )


if __name__ == "__main__":
    if "--child" in sys.argv:
        i = sys.argv.index("--child")
        child(sys.argv[i + 1], Path(sys.argv[i + 2]))
    else:
        main(int(sys.argv[sys.argv.index("--rounds") + 1]) if "--rounds" in sys.argv else 3)

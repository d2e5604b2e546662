"""A warm compile of the log density: nutpie's own wrappers against bayes_rheo's cached ones.

    python3 -m uv run python benchmarks/compile_cache.py [--repeats 3] [DATASET ...]

Each sample is one fresh process that builds the default model on the datasets (the
bundled acrylic-ellipse-10kPa by default) and times the compile alone: nutpie's
``compile_pymc_model`` or :func:`bayes_rheo.inference.native.compile_pymc_model`. A first
process of each kind fills the caches (not counted); then the two alternate, so both
see the same machine. Printed: every sample, the medians and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys

from bayes_rheo.io.resources import BUNDLED_DATA

ONE = """
import sys, time
from bayes_rheo.inference.fit import exact_arithmetic
from bayes_rheo.inference.model import build_model
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.spec import DEFAULT_MODEL, load_spec
from bayes_rheo.problem import resolve
kind, paths = sys.argv[1], sys.argv[2:]
model = build_model(resolve(load_datasets(paths), load_spec(DEFAULT_MODEL)))
if kind == "nutpie":
    from nutpie import compile_pymc_model
else:
    from bayes_rheo.inference.native import compile_pymc_model
start = time.perf_counter()
with exact_arithmetic():
    compiled = compile_pymc_model(model, jitter_rvs=set())
print(time.perf_counter() - start, getattr(compiled, "from_cache", False))
"""


def sample(kind: str, paths: list[str]) -> tuple[float, str]:
    run = subprocess.run(
        [sys.executable, "-c", ONE, kind, *paths], capture_output=True, text=True, check=True
    )
    seconds, cached = run.stdout.split()[-2:]
    return float(seconds), cached


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("datasets", nargs="*")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    paths = args.datasets or [str(BUNDLED_DATA / "acrylic-ellipse-10kPa")]
    for kind in ("nutpie", "bayes_rheo"):
        seconds, _ = sample(kind, paths)
        print(f"warm-up {kind}: {seconds:.2f} s", flush=True)
    times = {"nutpie": [], "bayes_rheo": []}
    for i in range(args.repeats):
        for kind in times:
            seconds, cached = sample(kind, paths)
            times[kind].append(seconds)
            print(
                f"run {i + 1} {kind}: {seconds:.2f} s (wrappers from cache: {cached})", flush=True
            )
    med = {k: statistics.median(v) for k, v in times.items()}
    print(
        f"median warm compile: nutpie {med['nutpie']:.2f} s, bayes_rheo {med['bayes_rheo']:.2f} s,"
        f" ratio {med['nutpie'] / med['bayes_rheo']:.2f}"
    )


if __name__ == "__main__":
    main()

"""Where the compile of the log density goes, and what one gradient costs.

Run: PYTENSOR_FLAGS=base_compiledir=$(mktemp -d) NUMBA_CACHE_DIR=$(mktemp -d) \
     python3 -m uv run python benchmarks/compile_profile.py [DATASET ...] [--top 12]

(empty caches: the cold compile a new machine meets; without the variables, whatever the
caches hold.) Compiles the model of the datasets (the bundled ones by default) as
``bayes-rheo fit`` does and prints: the seconds of nutpie's two wrappers (the log density
with its gradient, the expansion of a draw) and of the rest (building, the gradient
graph, PyTensor's rewrites); numba's compile time per function, exclusive of the
functions it compiled inside it, summed by name, the ``--top`` largest; one log density
+ gradient through nutpie's compiled function and one direct call of the fused kernel,
medians of 5 x 500 calls (the log density at the sampler's start, the kernel at the
model's support point, its inputs taken from the model's graph).
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse
import collections
import time

import numpy as np
import pytensor
from numba.core import event
from pytensor.graph.traversal import ancestors

import bayes_rheo.inference.native as native
from bayes_rheo.forward import kernel
from bayes_rheo.inference.fit import _native_logp, compile_model
from bayes_rheo.inference.ops import LogSpeedBatch
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import shipped
from bayes_rheo.io.spec import load_spec
from bayes_rheo.problem import resolve


class _Compiles(event.Listener):
    """numba's compile events: seconds per function, exclusive of nested compiles."""

    def __init__(self):
        self.stack, self.exclusive, self.count = [], collections.Counter(), collections.Counter()

    def on_start(self, ev):
        func = getattr(ev.data.get("dispatcher"), "py_func", None)
        name = f"{func.__module__}.{func.__qualname__}" if func else "?"
        self.stack.append([name, time.perf_counter(), 0.0])

    def on_end(self, ev):
        name, start, nested = self.stack.pop()
        took = time.perf_counter() - start
        self.exclusive[name] += took - nested
        self.count[name] += 1
        if self.stack:
            self.stack[-1][2] += took


def _median_us(call, repeats=5, n=500):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(n):
            call()
        times.append((time.perf_counter() - start) / n)
    return 1e6 * float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("datasets", nargs="*")
    parser.add_argument("--top", type=int, default=12)
    args = parser.parse_args()
    problem = resolve(load_datasets(args.datasets or [shipped("data")]), load_spec())
    wrappers = {}
    cfunc = native._cfunc

    def timed(kind, *rest):
        start = time.perf_counter()
        out = cfunc(kind, *rest)
        wrappers[kind] = time.perf_counter() - start
        return out

    native._cfunc = timed
    compiles = _Compiles()
    event.register("numba:compile", compiles)
    start = time.perf_counter()
    model, compiled = compile_model(problem)
    total = time.perf_counter() - start
    event.unregister("numba:compile", compiles)
    native._cfunc = cfunc
    print(f"compile {total:.1f} s ({'cache' if compiled.from_cache else 'compiled'}): "
          f"log density wrapper {wrappers['logp']:.1f} s, expand wrapper "
          f"{wrappers['expand']:.1f} s, the rest {total - sum(wrappers.values()):.1f} s")  # fmt: skip
    print(f"numba compile events, exclusive, the {args.top} largest "
          f"(of {sum(compiles.exclusive.values()):.1f} s):")  # fmt: skip
    for name, seconds in compiles.exclusive.most_common(args.top):
        print(f"  {seconds:6.2f} s  x{compiles.count[name]:<3d} {name}")
    logp = _native_logp(compiled)
    x = np.asarray(compiled.initial_point_func(0), dtype=float)
    logp(x)
    # the kernel's own inputs at the sampler's start, evaluated from the model's graph
    node = next(
        v.owner
        for v in ancestors([model.logp()])
        if v.owner is not None and isinstance(v.owner.op, LogSpeedBatch)
    )
    inputs = pytensor.function(
        model.value_vars, node.inputs, mode="FAST_COMPILE", on_unused_input="ignore"
    )
    start_point = model.initial_point()
    params, layout, offsets, r_eval = inputs(*[start_point[v.name] for v in model.value_vars])
    kernel.log_speed_batch(params, layout, offsets, r_eval)
    print(f"one log density + gradient {_median_us(lambda: logp(x)):.0f} us; the fused kernel "
          f"alone {_median_us(lambda: kernel.log_speed_batch(params, layout, offsets, r_eval)):.0f} us")  # fmt: skip


if __name__ == "__main__":
    main()

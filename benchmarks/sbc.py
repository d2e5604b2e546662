"""Simulation-based calibration and the batch layer's scaling (slow, opt-in).

Run: python3 -m uv run python benchmarks/sbc.py [--hierarchy] [--reps 100] [--out DIR]
     [--draws 1000] [--tune 500] [--workers 2]   (the recorded run: --draws 500)
     python3 -m uv run python benchmarks/sbc.py --scaling [--sizes 4 12] [--repeats 3]

The calibration is a thin call of ``bayes-rheo sbc`` (bayes_rheo.batch.sbc): by default
on the bundled acrylic-ellipse 10 kPa dataset (one particle type), with ``--hierarchy``
on all eight bundled datasets under the default shape+material hierarchy. Rerunning the
same command resumes: finished replications are skipped.

``--scaling`` times fits of one chain of 1000 + 1000 on the ellipse dataset: a plain
loop in a fresh process (import, compile once, fit), and the batch layer on a fresh
local cluster of one worker, each at two batch sizes, and two workers at the larger.
It prints the throughput of each, the two-to-one ratio, and splits each wall time into
a one-off cost and a cost per task (a line through the two sizes): the batch layer's
per-task overhead is the difference of the slopes. First, it times 1000 tasks that do
nothing (``--repeats 0``: only these): the layer's own cost per task.
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bayes_rheo.batch import Task, run, sbc
from bayes_rheo.batch.core import local_cluster
from bayes_rheo.cli import main as cli
from bayes_rheo.io.resources import BUNDLED_DATA

ELLIPSE = BUNDLED_DATA / "acrylic-ellipse-10kPa"


SCALING = dict(draws=1000, tune=1000, chains=1, thin_to=99, seed=7)


def _work(n_tasks: int):
    return sbc.tasks("cooperative", [str(ELLIPSE)], n_tasks, **SCALING)


def _loop(n_tasks: int) -> None:
    """The plain loop, in a fresh process as a worker is: import, compile once, fit."""
    for task in _work(n_tasks):
        sbc.replicate(**task.kwargs)


def _fit_line(n: list[int], t: list[float]) -> tuple[float, float]:
    """Least-squares line t = fixed + per_task * n."""
    per_task, fixed = np.polyfit(n, t, 1)
    return float(fixed), float(per_task)


def _layer_cost() -> float:
    """Return the batch layer's own seconds per task (scheduling, round trip, record).

    Measured with tasks that do nothing, on one running cluster of one worker.
    """
    empty = {}
    with local_cluster(1) as c:
        for n in (1, 1001):
            with tempfile.TemporaryDirectory() as tmp:
                work = [Task(f"t{i:04d}", "bayes_rheo.batch.checks:echo", {}) for i in range(n)]
                t = time.perf_counter()
                run(work, tmp, scheduler=c.scheduler_address)
                empty[n] = time.perf_counter() - t
    return (empty[1001] - empty[1]) / 1000


def scaling(sizes: list[int], repeats: int) -> None:
    """Wall times of a fresh-process loop and of the batch layer, at two batch sizes.

    The slope of wall time against the number of tasks is the cost per task; the
    intercept is the one-off cost (imports, compile, and for the batch layer the
    cluster). The batch layer's overhead per task is the difference of the slopes.
    """
    layer = _layer_cost()
    print(f"tasks that do nothing, 1 worker: {layer * 1e3:.1f} ms per task", flush=True)
    if not repeats:
        return
    rows = []
    for rep in range(repeats):
        for n in sizes:
            t = time.perf_counter()
            subprocess.run([sys.executable, __file__, "--loop", str(n)], check=True)
            rows.append(("loop", n, time.perf_counter() - t))
            for workers in (1, 2) if n == max(sizes) else (1,):
                with tempfile.TemporaryDirectory() as tmp:
                    t = time.perf_counter()
                    report = run(_work(n), tmp, workers=workers)
                    rows.append((f"{workers}w", n, time.perf_counter() - t))
                assert not report.failed, report.failed
            now = rows[-(3 if n == max(sizes) else 2) :]
            print(
                f"  repeat {rep + 1}: " + ", ".join(f"{k} x{m} {w:.1f} s" for k, m, w in now),
                flush=True,
            )

    def median(kind, n):
        return float(np.median([w for k, m, w in rows if k == kind and m == n]))

    print(
        f"\nfits of 1 chain x (1000 + 1000) on one ellipse dataset; medians of {repeats} "
        "repeats, each from a fresh process:"
    )
    for kind in ("loop", "1w", "2w"):
        for n in sizes:
            if any(k == kind and m == n for k, m, _ in rows):
                w = median(kind, n)
                print(f"  {kind:>4} x {n:>2} tasks: {w:6.1f} s ({n / w * 3600:.0f} fits per hour)")
    big = max(sizes)
    print(
        f"  throughput 2 workers / 1 worker at {big} tasks: {median('1w', big) / median('2w', big):.2f}"
    )
    lf, lt = _fit_line(sizes, [median("loop", n) for n in sizes])
    bf, bt = _fit_line(sizes, [median("1w", n) for n in sizes])
    print(f"  plain loop: one-off {lf:.1f} s, then {lt:.2f} s per task")
    print(f"  batch, 1 worker: one-off {bf:.1f} s, then {bt:.2f} s per task")
    print(
        f"  per-task overhead of the batch layer: {bt - lt:+.2f} s ({(bt - lt) / lt:+.1%}; "
        f"target < 5%); one-off overhead {bf - lf:+.1f} s (the cluster and the worker's start)"
    )
    print(
        f"  the layer alone (tasks that do nothing): {layer * 1e3:.1f} ms per task, "
        f"{layer / lt:.2%} of a {lt:.1f} s fit"
    )


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--hierarchy", action="store_true")
    parser.add_argument("--reps", type=int, default=100)
    parser.add_argument("--draws", type=int, default=1000)
    parser.add_argument("--tune", type=int, default=500)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--scaling", action="store_true")
    parser.add_argument("--sizes", type=int, nargs=2, default=[4, 12])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--loop", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.loop is not None:
        return _loop(args.loop)
    if args.scaling:
        return scaling(args.sizes, args.repeats)
    design = [] if args.hierarchy else ["--design", str(ELLIPSE)]
    out = args.out or Path("results") / ("sbc-hierarchy" if args.hierarchy else "sbc-ellipse")
    return cli(
        ["sbc", *design, "--replications", str(args.reps), "--out", str(out), "--draws",
         str(args.draws), "--tune", str(args.tune), "--workers", str(args.workers)]
    )  # fmt: skip


if __name__ == "__main__":
    raise SystemExit(main())

"""Simulation-based calibration and the batch layer's scaling (slow, opt-in).

Run: python3 -m uv run python benchmarks/sbc.py [--hierarchy] [--reps 100] [--out DIR]
     [--draws 500] [--tune 500] [--workers 2]
     python3 -m uv run python benchmarks/sbc.py --scaling [--tasks 8]

The calibration is a thin call of ``bayes-rheo sbc`` (bayes_rheo.batch.sbc): by default
on the bundled acrylic-ellipse 10 kPa dataset (one particle type), with ``--hierarchy``
on all eight bundled datasets under the default shape+material hierarchy. Rerunning the
same command resumes: finished replications are skipped.

``--scaling`` times ``--tasks`` small fits (one chain of 200 + 200 on the ellipse
dataset) three ways in one run: a plain loop in this process, the batch layer on one
worker, and on two; it prints the throughput of each, the two-to-one ratio, and the
batch layer's per-task overhead against the loop (one worker against the loop, after
each side's one-off compilation is taken out).
"""

import argparse
import tempfile
import time
from pathlib import Path

from bayes_rheo.batch import run, sbc
from bayes_rheo.cli import BUNDLED_DATA
from bayes_rheo.cli import main as cli

ELLIPSE = BUNDLED_DATA / "acrylic-ellipse-10kPa"


def scaling(n_tasks: int) -> None:
    settings = dict(draws=200, tune=200, chains=1, thin_to=99, seed=7)
    work = sbc.tasks("cooperative", [str(ELLIPSE)], n_tasks, **settings)
    times = {}
    with tempfile.TemporaryDirectory() as tmp:
        # the loop: the same task function, in this process, compile included once
        t = time.perf_counter()
        first = time.perf_counter()
        for i, task in enumerate(work):
            sbc.replicate(**task.kwargs)
            if i == 0:
                first = time.perf_counter() - t
        times["loop"] = time.perf_counter() - t
        loop_per_task = (times["loop"] - first) / max(n_tasks - 1, 1)
        for workers in (1, 2):
            t = time.perf_counter()
            report = run(work, Path(tmp) / f"w{workers}", workers=workers)
            times[workers] = time.perf_counter() - t
            assert not report.failed, report.failed
            seconds = sorted(r["seconds"] for r in report.records.values())
            if workers == 1:
                # per task after the worker's first (which compiles), wall over tasks
                per_task = (times[1] - seconds[-1]) / max(n_tasks - 1, 1)
    print(f"{n_tasks} tasks (1 chain x (200 + 200), one ellipse dataset):")
    print(f"  plain loop: {times['loop']:.0f} s ({n_tasks / times['loop'] * 3600:.0f} per hour)")
    for w in (1, 2):
        print(
            f"  batch, {w} worker(s): {times[w]:.0f} s ({n_tasks / times[w] * 3600:.0f} per hour)"
        )
    print(f"  throughput 2 workers / 1 worker: {times[1] / times[2]:.2f}")
    print(
        f"  per task after compilation: loop {loop_per_task:.1f} s, batch (1 worker) "
        f"{per_task:.1f} s: overhead {per_task / loop_per_task - 1:+.1%} (target < 5%)"
    )


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--hierarchy", action="store_true")
    parser.add_argument("--reps", type=int, default=100)
    parser.add_argument("--draws", type=int, default=500)
    parser.add_argument("--tune", type=int, default=500)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--scaling", action="store_true")
    parser.add_argument("--tasks", type=int, default=8)
    args = parser.parse_args()
    if args.scaling:
        return scaling(args.tasks)
    design = [] if args.hierarchy else ["--design", str(ELLIPSE)]
    out = args.out or Path("results") / ("sbc-hierarchy" if args.hierarchy else "sbc-ellipse")
    return cli(
        ["sbc", *design, "--replications", str(args.reps), "--out", str(out), "--draws",
         str(args.draws), "--tune", str(args.tune), "--workers", str(args.workers)]
    )  # fmt: skip


if __name__ == "__main__":
    raise SystemExit(main())

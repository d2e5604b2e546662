"""Simulation-based calibration and the batch layer's scaling (slow, opt-in).

Run: python3 -m uv run python benchmarks/sbc.py [--hierarchy] [--reps 100] [--out DIR]
     [--draws 1000] [--tune 500] [--workers 2]
     python3 -m uv run python benchmarks/sbc.py --scaling [--tasks 8]

The calibration is a thin call of ``bayes-rheo sbc`` (bayes_rheo.batch.sbc): by default
on the bundled acrylic-ellipse 10 kPa dataset (one particle type), with ``--hierarchy``
on all eight bundled datasets under the default shape+material hierarchy. Rerunning the
same command resumes: finished replications are skipped.

``--scaling`` times ``--tasks`` fits (one chain of 1000 + 1000 on the ellipse dataset)
three ways in one run: a plain loop in this process, the batch layer on one worker, and
on two; it prints the throughput of each, the two-to-one ratio, and the batch layer's
overhead against the loop (one worker, its cluster's start-up measured apart and taken
out; both sides compile once).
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
    from distributed import Client, LocalCluster

    settings = dict(draws=1000, tune=1000, chains=1, thin_to=99, seed=7)
    work = sbc.tasks("cooperative", [str(ELLIPSE)], n_tasks, **settings)
    times = {}
    t = time.perf_counter()
    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as c:
        Client(c).close()
    startup = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        for task in work:  # the same task function in this process, compiled once
            sbc.replicate(**task.kwargs)
        times["loop"] = time.perf_counter() - t
        for workers in (1, 2):
            t = time.perf_counter()
            report = run(work, Path(tmp) / f"w{workers}", workers=workers)
            times[workers] = time.perf_counter() - t
            assert not report.failed, report.failed
    print(f"{n_tasks} tasks (1 chain x (1000 + 1000), one ellipse dataset), one run:")
    print(f"  plain loop: {times['loop']:.0f} s ({n_tasks / times['loop'] * 3600:.0f} per hour)")
    for w in (1, 2):
        print(
            f"  batch, {w} worker(s): {times[w]:.0f} s ({n_tasks / times[w] * 3600:.0f} per hour)"
        )
    print(f"  throughput 2 workers / 1 worker: {times[1] / times[2]:.2f}")
    overhead = times[1] - startup - times["loop"]
    print(
        f"  batch layer on 1 worker against the loop: {overhead:+.1f} s over {n_tasks} tasks "
        f"({overhead / n_tasks:+.2f} s per task, {overhead / times['loop']:+.1%}; target < 5%), "
        f"after the cluster's start-up of {startup:.1f} s"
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

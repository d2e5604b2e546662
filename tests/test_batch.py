"""The batch layer on a local Dask cluster: tiny fits, a killed worker, resume, failures."""

import json

import pytest

from bayes_rheo.batch import Task, run, sbc
from bayes_rheo.cli import BUNDLED_DATA

DESIGN = [str(BUNDLED_DATA / "acrylic-ellipse-10kPa")]
SETTINGS = dict(draws=30, tune=30, chains=1, thin_to=19, seed=5)


def tiny_fits(n=4):
    return sbc.tasks("cooperative", DESIGN, n, **SETTINGS)


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    report = run(tiny_fits(), out, serial=True)
    assert report.failed == [] and len(report.finished) == 4
    return {k: r["result"] for k, r in report.records.items()}


def test_a_killed_worker_loses_nothing_and_results_equal_the_serial_run(serial, tmp_path):
    work = tiny_fits()
    marker = tmp_path / "killed"
    # the second fit kills its worker the first time it starts
    work[1] = Task(
        work[1].key,
        "bayes_rheo.batch.checks:die_once",
        {"marker": str(marker), "func": work[1].func, "kwargs": work[1].kwargs},
    )
    failing = Task("rep-bad", "bayes_rheo.batch.checks:fail", {"message": "a broken fit"})
    lines = []
    report = run([*work, failing], tmp_path / "out", workers=2, progress=lines.append)
    print("\n".join(lines))
    print(report.line())
    assert marker.exists()  # a worker did die mid-task
    assert sorted(report.finished) == sorted(t.key for t in work)
    assert report.failed == ["rep-bad"]
    assert "RuntimeError: a broken fit" in report.records["rep-bad"]["error"]
    for key, result in serial.items():
        assert report.records[key]["result"] == result, key
    # each result is its own file, with its settings and seed
    record = json.loads((tmp_path / "out" / "rep-0002.json").read_text())
    assert record["kwargs"]["seed"] == 5 and record["kwargs"]["index"] == 2
    # the same command again does no work (and reruns only the failed task)
    again = run([*work, failing], tmp_path / "out", workers=2)
    assert sorted(again.resumed) == sorted(t.key for t in work)
    assert again.finished == [] and again.failed == ["rep-bad"]


def test_sbc_summary_counts_ranks(serial, tmp_path):
    out = tmp_path / "sbc"
    run(tiny_fits(), out, serial=True)
    report = sbc.summarize(out, figure=False)
    assert report["replications"] == 4
    names = set(report["quantities"])
    assert {"mu_s[acrylic-ellipse]", "A[acrylic-ellipse]", "b[acrylic-ellipse]"} <= names
    for q in report["quantities"].values():
        assert sum(q["counts"]) == 4

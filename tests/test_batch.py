"""The batch layer on a local Dask cluster: tiny fits, a killed worker, resume, failures."""

import json
import socket

import arviz as az
import numpy as np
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


@pytest.fixture
def dashboard_port_taken():
    """Another Dask cluster's port 8787: a batch must not need it (nor warn about it)."""
    with socket.socket() as sock:
        try:
            sock.bind(("127.0.0.1", 8787))
            sock.listen()
        except OSError:
            pass  # taken already
        yield


def test_a_killed_worker_loses_nothing_and_results_equal_the_serial_run(
    serial, tmp_path, dashboard_port_taken
):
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
    for name, q in report["quantities"].items():
        assert sum(q["counts"]) == 4
        assert 9 <= q["ranked_among_median"] <= 19, name


def test_a_rerun_with_other_settings_is_refused(serial, tmp_path):
    out = tmp_path / "sbc"
    run(tiny_fits(1), out, serial=True)
    other = sbc.tasks("cooperative", DESIGN, 1, **{**SETTINGS, "draws": 40})
    with pytest.raises(ValueError, match=r"rep-0000\.json.*draws = 30 there, 40 now"):
        run(other, out, serial=True)


def test_ranks_among_draws_thinned_to_the_ess_are_uniform_where_raw_ones_are_not():
    from scipy import signal, stats

    rng = np.random.default_rng(3)
    n_rep, n_draw, rho = 2000, 1000, 0.98  # bulk ESS about 10
    # stationary AR(1) chains of a N(0, 1) posterior, and truths drawn from it
    shocks = rng.normal(size=(n_rep, n_draw)) * np.sqrt(1 - rho**2)
    shocks[:, 0] = rng.normal(size=n_rep)
    chains = signal.lfilter([1.0], [1.0, -rho], shocks, axis=1)
    truths = rng.normal(size=n_rep)

    def pvalue(thin):
        u = []
        for chain, truth in zip(chains, truths, strict=True):
            n = 99 if not thin else min(99, int(az.ess(chain[None, :], method="bulk")))
            rank, among = sbc.thinned_rank(chain, truth, n)
            u.append((rank + rng.uniform()) / (among + 1))
        counts, _ = np.histogram(u, bins=10, range=(0, 1))
        return stats.chisquare(counts).pvalue, counts

    p_raw, raw = pvalue(thin=False)
    p_thin, thinned = pvalue(thin=True)
    assert p_raw < 1e-3 and raw[0] + raw[-1] > 0.23 * n_rep, raw  # clustered draws: U shape
    assert p_thin > 0.01, thinned


def test_the_sbc_command_reports_resumes_and_refuses_other_settings(tmp_path, capsys):
    from bayes_rheo.cli import main

    out = tmp_path / "sbc"
    args = ["sbc", "--design", *DESIGN, "--replications", "2", "--out", str(out), "--serial",
            "--draws", "30", "--tune", "30", "--thin-to", "19", "--seed", "5"]  # fmt: skip
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "2 finished, 0 resumed" in first and "b[acrylic-ellipse]" in first
    assert "ESS median" in first
    assert (out / "report.json").exists() and (out / "ranks.png").exists()
    assert main(args) == 0
    assert "0 finished, 2 resumed" in capsys.readouterr().out
    other = list(args)
    other[other.index("--draws") + 1] = "40"
    assert main(other) == 1
    err = capsys.readouterr().err
    assert "rep-0000.json" in err and "draws = 30 there, 40 now" in err

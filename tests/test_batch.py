"""The batch layer on a local Dask cluster: tiny fits, a killed worker, resume, failures."""

import json
import shutil
import socket

import arviz as az
import numpy as np
import pytest

from bayes_rheo.batch import Task, run, sbc
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.spec import DEFAULT_MODEL

DESIGN = [str(BUNDLED_DATA / "acrylic-ellipse-10kPa")]
SETTINGS = dict(draws=30, tune=30, chains=1, thin_to=19, seed=5)


def tiny_fits(n=4):
    # the spec as bayes-rheo sbc names it: the CLI's runs in this process reuse the model
    # these compile and the prior draws they make
    return sbc.tasks(str(DEFAULT_MODEL), DESIGN, n, **SETTINGS)


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """Two tiny fits run one after another here: their folder and results."""
    out = tmp_path_factory.mktemp("serial")
    report = run(tiny_fits(2), out, serial=True)
    assert report.failed == [] and len(report.finished) == 2
    return out, {k: r["result"] for k, r in report.records.items()}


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
    # one fit on the cluster (its result must be the serial run's to the bit), one task
    # that kills its worker the first time it starts, and one that fails
    (fit,) = tiny_fits(1)
    marker, log = tmp_path / "killed", tmp_path / "dies.log"
    dies = Task(
        "rep-dies",
        "bayes_rheo.batch.checks:die_once",
        {"marker": str(marker), "func": f"{CHECKS}:note_run", "kwargs": {"log": str(log)}},
    )
    failing = Task("rep-bad", "bayes_rheo.batch.checks:fail", {"message": "a broken fit"})
    work = [fit, dies]
    lines = []
    report = run([*work, failing], tmp_path / "out", workers=2, progress=lines.append)
    print("\n".join(lines))
    print(report.line())
    assert marker.exists()  # a worker did die mid-task ...
    assert len(log.read_text().splitlines()) == 1  # ... and its task ran once, elsewhere
    assert sorted(report.finished) == sorted(t.key for t in work)
    assert report.failed == ["rep-bad"]
    assert "RuntimeError: a broken fit" in report.records["rep-bad"]["error"]
    assert report.records[fit.key]["result"] == serial[1][fit.key]
    # each result is its own file, with its settings and seed
    record = json.loads((tmp_path / "out" / "rep-0000.json").read_text())
    assert record["kwargs"]["seed"] == 5 and record["kwargs"]["index"] == 0
    # the same command again does no work (and reruns only the failed task)
    again = run([*work, failing], tmp_path / "out", workers=2)
    assert sorted(again.resumed) == sorted(t.key for t in work)
    assert again.finished == [] and again.failed == ["rep-bad"]


def test_sbc_summary_counts_ranks(serial, tmp_path):
    out = tmp_path / "sbc"
    shutil.copytree(serial[0], out)  # the summary writes report.json beside the results
    report = sbc.summarize(out, figure=False)
    assert report["replications"] == 2
    names = set(report["quantities"])
    assert {"mu_s[acrylic-ellipse]", "A[acrylic-ellipse]", "b[acrylic-ellipse]"} <= names
    for name, q in report["quantities"].items():
        assert sum(q["counts"]) == 2
        assert 9 <= q["ranked_among_median"] <= 19, name


def test_a_rerun_with_other_settings_is_refused(serial, tmp_path):
    out = tmp_path / "sbc"
    out.mkdir()
    shutil.copy(serial[0] / "rep-0000.json", out / "rep-0000.json")
    other = sbc.tasks(str(DEFAULT_MODEL), DESIGN, 1, **{**SETTINGS, "draws": 40})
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
    # four replications, as the serial fixture's: this process has their prior draws
    args = ["sbc", "--design", *DESIGN, "--replications", "4", "--out", str(out), "--serial",
            "--draws", "30", "--tune", "30", "--thin-to", "19", "--seed", "5"]  # fmt: skip
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "4 finished, 0 resumed" in first and "b[acrylic-ellipse]" in first
    assert "ESS median" in first
    assert (out / "report.json").exists() and (out / "ranks.png").exists()
    assert main(args) == 0
    assert "0 finished, 4 resumed" in capsys.readouterr().out
    other = list(args)
    other[other.index("--draws") + 1] = "40"
    assert main(other) == 1
    err = capsys.readouterr().err
    assert "rep-0000.json" in err and "draws = 30 there, 40 now" in err


CHECKS = "bayes_rheo.batch.checks"


def _design_copy(tmp_path):
    import shutil

    copy = tmp_path / "data" / "acrylic-ellipse-10kPa"
    shutil.copytree(DESIGN[0], copy)
    return copy


def _finish_without_fitting(out, tasks):
    """Write ``done`` records for the tasks, as a finished batch leaves them."""
    out.mkdir(parents=True, exist_ok=True)
    for task in tasks:
        record = {"key": task.key, "func": task.func, "kwargs": task.kwargs,
                  "identity": task.fingerprint(), "status": "done", "result": {}}  # fmt: skip
        (out / f"{task.key}.json").write_text(json.dumps(record))


def test_a_folder_made_from_other_data_or_spec_is_refused_and_paths_do_not_matter(
    tmp_path, monkeypatch
):
    from bayes_rheo.errors import InputError

    design = _design_copy(tmp_path)
    out = tmp_path / "sbc"
    _finish_without_fitting(out, sbc.tasks("cooperative", [str(design)], 2, **SETTINGS))
    # the same design by a relative path, the same spec by its file: resumed
    monkeypatch.chdir(tmp_path)
    from bayes_rheo.io.spec import MODELS

    same = sbc.tasks(
        str(MODELS / "cooperative.toml"), ["data/acrylic-ellipse-10kPa"], 2, **SETTINGS
    )
    assert run(same, out, serial=True).resumed == ["rep-0000", "rep-0001"]
    # P_se edited in place: the data are not those the results were made from
    meta = design / "meta.toml"
    meta.write_text(meta.read_text().replace("P_se = 200.0", "P_se = 400.0"))
    edited = sbc.tasks("cooperative", ["data/acrylic-ellipse-10kPa"], 2, **SETTINGS)
    with pytest.raises(InputError, match=r"rep-0000\.json: .*other data \(data_hash = "):
        run(edited, out, serial=True)
    # another spec under the same name
    spec = tmp_path / "cooperative.toml"
    text = (MODELS / "cooperative.toml").read_text()
    spec.write_text(text.replace("sigma = 0.7", "sigma = 0.6"))
    meta.write_text(meta.read_text().replace("P_se = 400.0", "P_se = 200.0"))
    other = sbc.tasks(str(spec), ["data/acrylic-ellipse-10kPa"], 2, **SETTINGS)
    with pytest.raises(InputError, match=r"spec_hash = "):
        run(other, out, serial=True)


def test_a_replication_refuses_data_changed_under_a_running_batch(tmp_path):
    from bayes_rheo.errors import InputError

    design = _design_copy(tmp_path)
    (task,) = sbc.tasks("cooperative", [str(design)], 1, **SETTINGS)
    meta = design / "meta.toml"
    meta.write_text(meta.read_text().replace("P_se = 200.0", "P_se = 400.0"))
    with pytest.raises(InputError, match="changed since the batch was set up"):
        sbc.replicate(**task.kwargs)


def test_the_cli_says_what_an_interrupted_batch_did(monkeypatch, capsys, tmp_path):
    import bayes_rheo.batch.core
    from bayes_rheo.batch.core import BatchReport, Interrupted
    from bayes_rheo.cli import main

    def interrupted(work, out, **kwargs):
        keys = [t.key for t in work]
        raise Interrupted(BatchReport(keys[:1], [], [], {}, 3.0, not_run=keys[1:]))

    monkeypatch.setattr(bayes_rheo.batch.core, "run", interrupted)
    out = str(tmp_path / "x")  # were the runner not replaced, nothing lands in the checkout
    code = main(["sbc", "--design", *DESIGN, "--replications", "3", "--serial", "--out", out])
    assert code == 130
    err = capsys.readouterr().err
    assert "bayes-rheo sbc: interrupted; 1 finished, 0 resumed (done before), 0 failed, " in err
    assert "2 not run, in 3 s; the same command resumes (finished results are kept)" in err


def test_refit_tasks_are_known_by_content_and_drop_records_of_fits_that_are_gone(tmp_path):
    from bayes_rheo.batch import refit
    from bayes_rheo.io.spec import MODELS, load_spec

    records = tmp_path / "fit.refits"
    records.mkdir()
    (records / "pooled.json").write_text(json.dumps({"status": "done", "kwargs": {}}))
    (records / "shape.json").write_text(json.dumps({"status": "done", "kwargs": {}}))
    spec = load_spec(MODELS / "pooled.toml")
    pending = {"pooled": (tmp_path / "fit.pooled.nc", MODELS / "pooled.toml", spec)}
    (task,) = refit.tasks(
        tmp_path / "fit.nc", "abc", pending, records, draws=10, tune=10, chains=1, seed=2
    )
    assert not (records / "pooled.json").exists()  # its fit is pending: the record is stale
    assert (records / "shape.json").exists()  # not pending: kept
    assert task.kwargs["target"] == str(tmp_path / "fit.pooled.nc")
    ident = task.fingerprint()
    assert ident["data_hash"] == "abc" and ident["spec_hash"] == spec.content_hash()
    assert not any(str(tmp_path) in str(v) for v in ident.values())


def test_p_local_calibration_tells_a_calibrated_probability_from_an_overconfident_one():
    rng = np.random.default_rng(5)
    n = 4000
    predicted = rng.uniform(size=n)
    # calibrated: the truth is local as often as predicted (realised as 0 or 1 here)
    realised = (rng.uniform(size=n) < predicted).astype(float)
    rows = sbc.local_calibration(predicted, realised)
    assert len(rows) == 5 and sum(r["walls"] for r in rows) == n
    assert all(r["within"] for r in rows), rows
    # overconfident: every wall called local with 0.9 that is local half the time
    rows = sbc.local_calibration(np.full(n, 0.9), (rng.uniform(size=n) < 0.5).astype(float))
    assert len(rows) == 1 and not rows[0]["within"]
    assert rows[0]["error"] == pytest.approx(np.sqrt(0.09 / n))

"""The bayes-rheo command end to end: fit, summary, compare; bad flags and files."""

import json

import pytest

from bayes_rheo.cli import main


def test_cli_fit_and_summary_end_to_end(small_fit, capsys):
    # the shared fit is `bayes-rheo fit` run into a folder that did not exist
    out = small_fit.path
    assert out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]
    assert f"creating the folder {out.parent}" in small_fit.stderr
    assert main(["summary", str(out), "--format", "json"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert set(summary) == {"parameters", "diagnostics"}
    assert [(p["name"], p["particle"]) for p in summary["parameters"]] == [
        (name, particle) for name in ("mu_s", "A", "b") for particle in ("acrylic-circle", "vi4")
    ]
    keys = {
        "name",
        "particle",
        "mean",
        "sd",
        "hdi_low",
        "hdi_high",
        "hdi_prob",
        "r_hat",
        "ess_bulk",
        "ess_tail",
        "prior_sd_ratio",
        "prior_dominated",
    }
    assert all(set(p) == keys for p in summary["parameters"])
    assert set(summary["diagnostics"]) == {"chains", "draws", "divergences", "sampling_time_s"}
    assert summary["diagnostics"]["chains"] == 1 and summary["diagnostics"]["draws"] == 30
    # the hierarchical fit carries what compare needs (the data, the spec)
    # 30 draws of one chain have not converged: no verdict unless forced
    assert main(["compare", str(out), "--format", "json"]) == 0
    withheld = json.loads(capsys.readouterr().out)
    assert withheld["converged"] is False and withheld["reasons"]
    assert set(withheld["verdict"].values()) == {"withheld"}
    assert main(["compare", str(out), "--format", "json", "--force"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["unreliable"] is True
    assert set(rep["verdict"]) == {"mu_s", "A", "b"}
    assert set(rep["verdict"].values()) <= {
        "shape",
        "material",
        "shape+material",
        "neither",
        "undetermined",
    }
    assert {c["contrast"] for c in rep["contrasts"]} == {"vi4 - acrylic (1 acrylic-circle)"}
    assert main(["compare", str(out), "--against", str(out)]) == 0
    assert "PSIS-LOO over datasets" in capsys.readouterr().out
    assert "warning:" in captured.err  # 30 draws cannot reach ESS 400
    assert main(["summary", str(out), "--format", "csv"]) == 0
    assert capsys.readouterr().out.startswith("name,particle,mean")

    from bayes_rheo.io.results import load

    dt = load(out)
    for group in ("posterior", "log_likelihood", "posterior_predictive", "observed_data"):
        assert group in dt.children
    assert dt.attrs["model_name"] == "cooperative" and "datasets" not in dt.attrs
    assert list(dt["datasets"]["dataset"].values) == ["acrylic-circle-10kPa", "vi4-0.58kPa"]
    assert len(dt.attrs["data_hash"]) == 64


def test_cli_rejects_bad_flags_and_files(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["fit", "--draws", "0"])
    assert exc.value.code == 2
    assert "positive whole number" in capsys.readouterr().err
    bad = tmp_path / "m.toml"
    bad.write_text("name = 'x'\n")
    assert main(["fit", "--model", str(bad)]) == 1
    assert "m.toml: priors: Field required" in capsys.readouterr().err
    assert main(["summary", str(tmp_path / "missing.nc")]) == 1
    assert "no such result file" in capsys.readouterr().err


@pytest.mark.slow  # one compare of the shared fit against itself: 40 s on loaded cores
def test_compare_exact_lodo_replaces_unreliable_dataset_psis(small_fit, capsys, monkeypatch):
    from bayes_rheo.analysis.reports import CompareReport
    from bayes_rheo.batch import lodo

    out = str(small_fit.path)
    asked = {}

    def exact_lodo(path, result, fits, **settings):  # the refits, without refitting
        asked.update(fits=list(fits), settings=settings)
        names = [ds.name for ds in result.datasets]
        return {
            model: {
                d: {"elpd": -10.0 - k - i, "mcse": 0.1, "ess": 50.0} for i, d in enumerate(names)
            }
            for k, model in enumerate(fits)
        }

    monkeypatch.setattr(lodo, "exact_lodo", exact_lodo)
    args = ["compare", out, "--against", out, "--exact-lodo", "--force", "--draws", "7"]
    assert main([*args, "--format", "json"]) == 0
    captured = capsys.readouterr()
    assert "PSIS-LOO is unreliable at the dataset level" in captured.err
    assert len(asked["fits"]) == 2 and asked["settings"]["draws"] == 7
    rep = json.loads(captured.out)
    assert [r["model"] for r in rep["lodo"]] == asked["fits"]
    assert rep["lodo"][0]["exact"] and rep["lodo"][1]["elpd_diff"] == pytest.approx(2.0)
    text = str(CompareReport(rep))  # the text compare prints of this report
    assert "the exact leave-one-dataset-out below replaces it" in text
    assert "exact leave-one-dataset-out over datasets" in text

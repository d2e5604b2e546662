"""The bayes-rheo command end to end: fit, summary, compare; bad flags and files."""

import json

import pytest

from bayes_rheo.cli import main
from bayes_rheo.io.resources import BUNDLED_DATA


def test_cli_fit_and_summary_end_to_end(tmp_path, capsys):
    out = tmp_path / "new" / "fit.nc"
    code = main(
        [
            "fit",
            str(BUNDLED_DATA / "acrylic-pentagon-10kPa"),
            str(BUNDLED_DATA / "acrylic-circle-10kPa"),
            "--draws",
            "30",
            "--tune",
            "30",
            "--chains",
            "1",
            "--seed",
            "5",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert code == 0 and out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]
    assert f"creating the folder {out.parent}" in capsys.readouterr().err
    assert main(["summary", str(out), "--format", "json"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert set(summary) == {"parameters", "diagnostics"}
    assert [(p["name"], p["particle"]) for p in summary["parameters"]] == [
        (name, particle)
        for name in ("mu_s", "A", "b")
        for particle in ("acrylic-circle", "acrylic-pentagon")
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
    assert [c["contrast"] for c in rep["contrasts"]][:1] == ["pentagon - circle (acrylic)"]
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
    assert "acrylic-pentagon-10kPa" in dt["datasets"]["dataset"].values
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

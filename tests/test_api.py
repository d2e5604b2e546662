"""The Python API (``import bayes_rheo as br``) answers as the command line prints.

The fit through ``br.fit`` against ``bayes-rheo fit``, draw for draw, is the README's
example (``test_readme.py``); here the answers of a result, read from the suite's
shared fit.
"""

import ast
import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pandas as pd
import pytest

import bayes_rheo as br
from bayes_rheo.analysis.reports import CompareReport
from bayes_rheo.cli import main

ROOT = Path(__file__).resolve().parent.parent


def test_import_bayes_rheo_loads_neither_pymc_nor_the_api_until_asked():
    code = (
        "import sys, bayes_rheo as br\n"
        "print('pymc' in sys.modules, 'bayes_rheo.api' in sys.modules)\n"
        "br.load_datasets\n"
        "print('pymc' in sys.modules, 'bayes_rheo.api' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False", "False", "True"]
    assert set(br.__all__) <= set(dir(br))


def test_the_version_is_the_one_in_pyproject():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert br.__version__ == project["version"]


def test_the_bundled_datasets_are_the_default():
    datasets = br.load_datasets()
    assert len(datasets) == 8 and not br.validate()
    assert br.load_spec().name == "cooperative" and br.load_spec("unpooled").name == "unpooled"


def test_a_result_answers_as_the_command_line_prints(small_fit, capsys, tmp_path):
    result = br.load(small_fit.path)
    table = result.summary()
    assert main(["summary", str(small_fit.path), "--format", "json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    rows = pd.DataFrame(printed["parameters"]).set_index(["name", "particle"])
    assert list(table.index) == list(rows.index)
    pd.testing.assert_series_equal(table["mean"], rows["mean"], check_names=False)
    assert table.attrs["diagnostics"] == printed["diagnostics"]
    assert any(note.startswith("NOT CONVERGED") for note in table.attrs["notes"])

    report = result.compare(force=True)
    assert isinstance(report, CompareReport) and not report.converged
    assert main(["compare", str(small_fit.path), "--format", "json", "--force"]) == 0
    assert capsys.readouterr().out == report.to_json() + "\n"
    assert main(["compare", str(small_fit.path), "--force"]) == 0
    assert capsys.readouterr().out == str(report) + "\n"
    assert set(report.verdict) == {"mu_s", "A", "b"}
    assert {"parameter", "contrast", "ratio_mean"} <= set(report.contrasts.columns)
    assert report._repr_html_().startswith("<pre>")
    withheld = result.compare()
    assert set(withheld.verdict.values()) == {"withheld"}
    name = result.tree.attrs.get("model_name", "result")
    with pytest.raises(ValueError, match=f"a fit of against is named '{name}'"):
        result.compare({name: result.tree}, force=True)  # it would replace the result

    saved = br.load(result.save(tmp_path / "again.nc"))
    assert saved.tree["posterior"].equals(result.tree["posterior"])
    assert [ds.name for ds in saved.datasets] == [ds.name for ds in result.datasets]


def _messages(path: Path) -> list[tuple[int, str]]:
    """Every string literal of a module that is not a docstring, with its line."""
    tree = ast.parse(path.read_text())
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    return [
        (node.lineno, node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant)
        and isinstance(node.value, str)
        and id(node) not in docstrings
    ]


def test_no_library_message_names_a_command_line_flag():
    flag = re.compile(r"(?<![\w-])--[a-z][a-z-]+")
    found = [
        f"{path.relative_to(ROOT)}:{line}: {text!r}"
        for path in sorted((ROOT / "bayes_rheo").rglob("*.py"))
        if path.name != "cli.py"
        for line, text in _messages(path)
        if flag.search(text)
    ]
    assert not found, "\n".join(found)

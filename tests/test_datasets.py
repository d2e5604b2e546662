"""Tests of the dataset format: every check names the file, the key or row, and the fix."""

from __future__ import annotations

import dataclasses
import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest

from bayes_rheo.io.datasets import (
    Dataset,
    DatasetError,
    Problem,
    dataset_files,
    load_dataset,
    load_datasets,
    validate,
    write_dataset,
)

NAME = "acrylic-ellipse-10kPa"

META = """\
dataset = "acrylic-ellipse-10kPa"
particle = "acrylic-ellipse"
material = "acrylic"
d = 0.0085
rho = 1140.0
[shape]
ellipse = 1.0
[cell]
R_i = 0.10
R_o = 0.27
wall_speed = 0.011
[stress]
P = 10000.0
P_se = 200.0
tau_i = 2450.0
tau_i_se = 120.0
tau_o = 600.0
tau_o_se = 60.0
[slow_run]
mu_s = 0.24
mu_s_se = 0.02
[provenance]
synthetic = true
note = "how it was made"
[provenance.truth]
A = 0.48
model = { kind = "nonlocal", b = 0.9 }
"""

HEADER = ["r", "v", "v_se", "phi", "phi_se", "dv", "dv_se"]


def default_rows() -> list[list[str]]:
    """Eight rings (CSV rows 2-9); phi and its se are not measured on row 5."""
    rows = []
    for k, r in enumerate(np.linspace(0.11, 0.25, 8)):
        v = 0.011 * np.exp(-(r - 0.10) / 0.02)
        phi, phi_se = ("", "") if k == 3 else (f"{0.60 + 0.01 * k:.3f}", "0.005")
        rows.append([f"{r:.4f}", f"{v:.6g}", f"{0.05 * v:.3g}", phi, phi_se, "0.001", "1e-4"])
    return rows


def write_csv(path: Path, header: list[str], rows: list[list[str]]) -> None:
    lines = [",".join(header)] + [",".join(row) for row in rows]
    path.write_text("\n".join(lines) + "\n")


def make_dataset(
    root: Path,
    name: str = NAME,
    meta: str | None = None,
    header: list[str] | None = None,
    rows: list[list[str]] | None = None,
) -> Path:
    """Write a valid dataset folder ``root/name`` (meta.toml renamed to match)."""
    folder = root / name
    folder.mkdir(parents=True)
    meta = META if meta is None else meta
    (folder / "meta.toml").write_text(meta.replace(f'dataset = "{NAME}"', f'dataset = "{name}"'))
    write_csv(folder / "profiles.csv", header or HEADER, default_rows() if rows is None else rows)
    return folder


def edit(file: Path, old: str, new: str) -> None:
    """Replace exactly one occurrence of ``old`` in ``file``."""
    text = file.read_text()
    assert text.count(old) == 1, f"{old!r} not unique in {file.name}"
    file.write_text(text.replace(old, new))


def set_cell(folder: Path, row: int, column: str, text: str) -> None:
    """Set one cell of profiles.csv, ``row`` numbered as in the file (header = 1)."""
    file = folder / "profiles.csv"
    lines = file.read_text().splitlines()
    fields = lines[row - 1].split(",")
    fields[lines[0].split(",").index(column)] = text
    lines[row - 1] = ",".join(fields)
    file.write_text("\n".join(lines) + "\n")


def add_columns(folder: Path, value: str, se: str, cells: tuple[str, str] = ("1.0", "0.1")):
    file = folder / "profiles.csv"
    lines = file.read_text().splitlines()
    lines = [f"{lines[0]},{value},{se}"] + [f"{line},{cells[0]},{cells[1]}" for line in lines[1:]]
    file.write_text("\n".join(lines) + "\n")


def only_problem_of(problems: list[Problem]) -> Problem:
    assert len(problems) == 1, "\n".join(map(str, problems))
    return problems[0]


def only_problem(folder: Path) -> Problem:
    return only_problem_of(validate(folder))


def assert_meta_problem(folder: Path, location: str, *fragments: str) -> Problem:
    problem = only_problem(folder)
    assert problem.file == folder / "meta.toml"
    assert problem.location == location, str(problem)
    for fragment in fragments:
        assert fragment in problem.message, str(problem)
    return problem


def assert_csv_problem(folder: Path, location: str, *fragments: str) -> Problem:
    problem = only_problem(folder)
    assert problem.file == folder / "profiles.csv"
    assert problem.location == location, str(problem)
    for fragment in fragments:
        assert fragment in problem.message, str(problem)
    return problem


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    return make_dataset(tmp_path / "data")


# --------------------------------------------------------------------------- valid data


def test_valid_dataset_loads(folder):
    assert validate(folder) == []
    ds = load_dataset(folder)
    assert isinstance(ds, Dataset)
    assert (ds.name, ds.particle, ds.material) == (NAME, "acrylic-ellipse", "acrylic")
    assert (ds.d, ds.rho, ds.R_i, ds.R_o, ds.wall_speed) == (0.0085, 1140.0, 0.10, 0.27, 0.011)
    assert (ds.P, ds.P_se, ds.tau_i, ds.tau_i_se, ds.tau_o, ds.tau_o_se) == (
        10000.0,
        200.0,
        2450.0,
        120.0,
        600.0,
        60.0,
    )
    assert (ds.slow_mu_s, ds.slow_mu_s_se) == (0.24, 0.02)
    assert ds.shape == {"ellipse": 1.0}
    assert ds.synthetic is True and ds.note == "how it was made"
    assert ds.truth == {"A": 0.48, "model": {"kind": "nonlocal", "b": 0.9}}
    assert ds.path == folder
    assert list(ds.profiles.columns) == HEADER
    assert all(dtype == np.float64 for dtype in ds.profiles.dtypes)
    assert len(ds.profiles) == 8
    np.testing.assert_allclose(ds.r, np.linspace(0.11, 0.25, 8), atol=1e-4)
    assert np.all(np.diff(ds.r) > 0)
    assert ds.v.shape == ds.v_se.shape == (8,) and np.all(ds.v > 0)
    assert np.isnan(ds.profiles["phi"].iloc[3]) and np.isnan(ds.profiles["phi_se"].iloc[3])
    assert ds.has("phi") and ds.has("dv") and ds.has("v")
    assert not ds.has("tau") and not ds.has("nonexistent")


def test_dataset_is_frozen(folder):
    ds = load_dataset(folder)
    with pytest.raises(dataclasses.FrozenInstanceError):
        ds.d = 1.0  # type: ignore[misc]


def test_optional_parts_may_be_absent(tmp_path):
    meta = META.split("[slow_run]")[0]
    for line in ("tau_i = 2450.0\n", "tau_i_se = 120.0\n", "tau_o = 600.0\n", "tau_o_se = 60.0\n"):
        meta = meta.replace(line, "")
    folder = make_dataset(tmp_path, meta=meta, header=["r", "v", "v_se"], rows=[["0.2", "1", "1"]])
    ds = load_dataset(folder)
    assert ds.tau_i is ds.tau_i_se is ds.tau_o is ds.tau_o_se is None
    assert ds.slow_mu_s is ds.slow_mu_s_se is None
    assert ds.synthetic is False and ds.note == "" and ds.truth == {}
    assert not ds.has("phi")


def test_integers_are_numbers_and_truth_is_free_form(folder):
    edit(folder / "meta.toml", "rho = 1140.0", "rho = 1140")
    with (folder / "meta.toml").open("a") as file:
        file.write('anything_goes = "yes"\n[provenance.truth.deep]\nx = 1\n')
    ds = load_dataset(folder)
    assert ds.rho == 1140.0 and isinstance(ds.rho, float)
    assert ds.truth["deep"] == {"x": 1}


def test_optional_column_entirely_empty_is_allowed(tmp_path):
    rows = [row[:3] + ["", ""] for row in default_rows()]
    folder = make_dataset(tmp_path, header=HEADER[:5], rows=rows)
    ds = load_dataset(folder)
    assert "phi" in ds.profiles.columns and not ds.has("phi")


def test_crlf_line_endings_and_trailing_blank_line(folder):
    file = folder / "profiles.csv"
    file.write_bytes(file.read_bytes().replace(b"\n", b"\r\n") + b"\r\n")
    assert validate(folder) == []
    set_cell(folder, 4, "v", "abc")
    file.write_bytes(file.read_bytes().replace(b"\n", b"\r\n"))
    assert_csv_problem(folder, "row 4, column v", "'abc' is not a number")


def test_path_may_name_a_file_of_the_dataset(folder):
    assert load_dataset(folder / "meta.toml").path == folder
    assert validate(folder / "profiles.csv") == []


# --------------------------------------------------------------------------- meta.toml


def test_broken_toml_reports_line(folder):
    edit(folder / "meta.toml", "rho = 1140.0", "rho = 1140.0 kg")
    problem = assert_meta_problem(folder, "line 5", "invalid TOML", "(at line 5, column")
    assert str(problem).startswith(f"{folder / 'meta.toml'}: line 5: invalid TOML")


def test_duplicate_toml_key_is_a_syntax_error(folder):
    edit(folder / "meta.toml", "d = 0.0085\n", "d = 0.0085\nd = 0.0085\n")
    assert_meta_problem(folder, "line 5", "invalid TOML")


@pytest.mark.parametrize(
    ("line", "location", "fragment"),
    [
        ('dataset = "acrylic-ellipse-10kPa"\n', "dataset", "missing required key 'dataset'"),
        ("d = 0.0085\n", "d", "missing required key 'd' at the top level"),
        ("R_o = 0.27\n", "cell.R_o", "missing required key 'R_o' in [cell]"),
        ("wall_speed = 0.011\n", "cell.wall_speed", "missing required key 'wall_speed'"),
        ("P = 10000.0\n", "stress.P", "missing required key 'P' in [stress]"),
        ("P_se = 200.0\n", "stress.P_se", "missing required key 'P_se' in [stress]"),
        ("mu_s_se = 0.02\n", "slow_run.mu_s_se", "missing required key 'mu_s_se'"),
    ],
)
def test_missing_required_key(folder, line, location, fragment):
    edit(folder / "meta.toml", line, "")
    assert_meta_problem(folder, location, fragment)


def test_missing_required_table(folder):
    edit(folder / "meta.toml", "[cell]\nR_i = 0.10\nR_o = 0.27\nwall_speed = 0.011\n", "")
    assert_meta_problem(folder, "cell", "missing required table [cell]")


def test_unknown_key_in_table(folder):
    edit(folder / "meta.toml", "R_o = 0.27", "R_o = 0.27\nR_0 = 0.27")
    problem = assert_meta_problem(folder, "cell.R_0")
    assert problem.message == "unknown key 'R_0' in [cell]; expected one of R_i, R_o, wall_speed"


def test_unknown_reference_value_in_stress(folder):
    edit(folder / "meta.toml", "P_se = 200.0", "P_se = 200.0\nmu_true = 0.3")
    assert_meta_problem(folder, "stress.mu_true", "unknown key 'mu_true' in [stress]", "tau_o_se")


def test_unknown_top_level_key_and_table(folder):
    edit(folder / "meta.toml", "rho = 1140.0", "rho = 1140.0\ndiameter = 0.0085")
    edit(folder / "meta.toml", "[slow_run]", "[slowrun]")
    problems = validate(folder)
    assert [p.location for p in problems] == ["diameter", "slowrun"]
    assert "unknown key 'diameter' in the top level" in problems[0].message
    assert "unknown table [slowrun] in the top level" in problems[1].message
    assert "slow_run" in problems[1].message


def test_unknown_key_in_provenance(folder):
    edit(folder / "meta.toml", "synthetic = true", "synthetic = true\nseed = 3")
    assert_meta_problem(folder, "provenance.seed", "unknown key 'seed' in [provenance]")


@pytest.mark.parametrize(
    ("old", "new", "location", "fragment"),
    [
        ("d = 0.0085", 'd = "0.0085"', "d", "expected a number [m], got string '0.0085'"),
        ("rho = 1140.0", "rho = true", "rho", "expected a number [kg/m^3], got boolean true"),
        ("R_i = 0.10", "R_i = [0.1]", "cell.R_i", "expected a number [m], got array"),
        ("P = 10000.0", "P = 1979-05-27", "stress.P", "expected a number [Pa], got date/time"),
        ('material = "acrylic"', "material = 3", "material", "expected a string, got number 3"),
        ("synthetic = true", 'synthetic = "yes"', "provenance.synthetic", "expected a boolean"),
        ("ellipse = 1.0", 'ellipse = "1"', "shape.ellipse", "expected a number, got string"),
    ],
)
def test_wrong_type(folder, old, new, location, fragment):
    edit(folder / "meta.toml", old, new)
    problems = [p for p in validate(folder) if p.location == location]
    assert len(problems) == 1, problems
    assert problems[0].file == folder / "meta.toml"
    assert fragment in problems[0].message


def test_number_where_table_expected(folder):
    edit(folder / "meta.toml", "[shape]\nellipse = 1.0\n", "")
    edit(folder / "meta.toml", "rho = 1140.0\n", "rho = 1140.0\nshape = 1.0\n")
    assert_meta_problem(folder, "shape", "expected a table, got number 1.0")


def test_empty_string_is_rejected(folder):
    edit(folder / "meta.toml", 'particle = "acrylic-ellipse"', 'particle = " "')
    assert_meta_problem(folder, "particle", "expected a non-empty string")


@pytest.mark.parametrize("text", ["nan", "inf", "-inf"])
def test_non_finite_toml_number(folder, text):
    edit(folder / "meta.toml", "d = 0.0085", f"d = {text}")
    assert_meta_problem(folder, "d", f"d = {text} is not a finite number")


@pytest.mark.parametrize("key", ["tau_i", "tau_i_se", "tau_o", "tau_o_se"])
def test_wall_stress_must_come_as_a_pair(folder, key):
    value = {"tau_i": "2450.0", "tau_i_se": "120.0", "tau_o": "600.0", "tau_o_se": "60.0"}[key]
    edit(folder / "meta.toml", f"{key} = {value}\n", "")
    a = key.removesuffix("_se")
    assert_meta_problem(
        folder, f"stress.{key}", f"missing key '{key}' in [stress]: {a} and {a}_se"
    )


@pytest.mark.parametrize(
    ("old", "location", "name", "unit"),
    [
        ("d = 0.0085", "d", "d", "m"),
        ("rho = 1140.0", "rho", "rho", "kg/m^3"),
        ("P = 10000.0", "stress.P", "P", "Pa"),
        ("wall_speed = 0.011", "cell.wall_speed", "wall_speed", "m/s"),
        ("R_i = 0.10", "cell.R_i", "R_i", "m"),
        ("P_se = 200.0", "stress.P_se", "P_se", "Pa"),
        ("tau_i_se = 120.0", "stress.tau_i_se", "tau_i_se", "Pa"),
        ("mu_s_se = 0.02", "slow_run.mu_s_se", "mu_s_se", ""),
    ],
)
@pytest.mark.parametrize("value", ["0", "-1.5"])
def test_non_positive_meta_value(folder, old, location, name, unit, value):
    edit(folder / "meta.toml", old, f"{name} = {value}")
    shown = f"{name} = {float(value):g}" + (f" {unit}" if unit else "")
    assert_meta_problem(folder, location, f"{shown} is not positive; expected {name} > 0")


def test_negative_wall_stress(folder):
    edit(folder / "meta.toml", "tau_o = 600.0", "tau_o = -600.0")
    assert_meta_problem(folder, "stress.tau_o", "tau_o = -600 Pa is negative; expected tau_o >= 0")


def test_shape_fraction_outside_unit_interval(folder):
    edit(folder / "meta.toml", "ellipse = 1.0", "ellipse = 1.5\ncircle = -0.5")
    problems = validate(folder)
    assert [p.location for p in problems] == ["shape.ellipse", "shape.circle"]
    assert "ellipse = 1.5; expected a number fraction 0 <= ellipse <= 1" in problems[0].message


def test_shape_fractions_must_sum_to_one(folder):
    edit(folder / "meta.toml", "ellipse = 1.0", "ellipse = 0.5\npentagon = 0.4")
    assert_meta_problem(folder, "shape", "sum to 0.9; expected 1 (tolerance 1e-06)")


def test_shape_sum_tolerance(folder):
    edit(folder / "meta.toml", "ellipse = 1.0", "ellipse = 0.5\ncircle = 0.5000000004")
    ds = load_dataset(folder)
    assert set(ds.shape) == {"ellipse", "circle"}


def test_empty_shape_table(folder):
    edit(folder / "meta.toml", "ellipse = 1.0\n", "")
    assert_meta_problem(folder, "shape", "[shape] is empty")


def test_shape_name_must_be_an_identifier(folder):
    edit(folder / "meta.toml", "ellipse = 1.0", '"round thing" = 1.0')
    assert_meta_problem(folder, "shape.round thing", "is not an identifier")


def test_radii_swapped_or_in_cm(folder):
    edit(folder / "meta.toml", "R_i = 0.10", "R_i = 0.30")
    assert_meta_problem(
        folder, "cell.R_o", "R_o = 0.27 m is not larger than R_i = 0.3 m", "expected R_i < R_o"
    )


def test_grain_diameter_in_cm(folder):
    edit(folder / "meta.toml", "d = 0.0085", "d = 0.85")
    problem = assert_meta_problem(folder, "d")
    assert problem.message == (
        "d = 0.85 m is larger than a tenth of the gap R_o - R_i = 0.17 m: is it in cm? "
        "expected metres"
    )


@pytest.mark.parametrize(
    ("old", "new", "location"),
    [("R_i = 0.10", "R_i = 10.0", "cell.R_i"), ("R_o = 0.27", "R_o = 27.0", "cell.R_o")],
)
def test_radius_in_cm(folder, old, new, location):
    edit(folder / "meta.toml", old, new)
    problems = [p for p in validate(folder) if p.file.name == "meta.toml"]
    assert [p.location for p in problems] == [location]
    assert "is larger than 5 m: is it in cm? expected metres" in problems[0].message


def test_truth_only_for_synthetic_data(folder):
    edit(folder / "meta.toml", "synthetic = true", "synthetic = false")
    assert_meta_problem(
        folder, "provenance.truth", "only allowed for synthetic", "synthetic = true"
    )


def test_dataset_name_must_match_folder(folder):
    edit(folder / "meta.toml", f'dataset = "{NAME}"', 'dataset = "other"')
    assert_meta_problem(folder, "dataset", "'other' does not match the folder name", NAME)


# --------------------------------------------------------------------------- profiles.csv


def test_non_numeric_cell(folder):
    set_cell(folder, 7, "v", "abc")
    problem = assert_csv_problem(folder, "row 7, column v")
    assert problem.message == "'abc' is not a number"
    assert str(problem) == f"{folder / 'profiles.csv'}: row 7, column v: 'abc' is not a number"


@pytest.mark.parametrize("text", ["nan", "NaN", "inf", "-Infinity", "1e999"])
def test_non_finite_cell(folder, text):
    set_cell(folder, 3, "v_se", text)
    assert_csv_problem(folder, "row 3, column v_se", f"'{text}' is not a finite number")


@pytest.mark.parametrize("text", ["1_0", "0x10", "1,5", "0.1 m"])
def test_odd_number_formats_are_not_numbers(folder, text):
    set_cell(folder, 6, "dv", text.replace(",", ";"))
    problem = assert_csv_problem(folder, "row 6, column dv", "is not a number")
    assert "leave value and se empty if not measured" in problem.message


def test_nan_text_in_optional_column_hints_at_empty_cells(folder):
    set_cell(folder, 2, "phi", "NaN")
    assert_csv_problem(folder, "row 2, column phi", "not a finite number", "leave value and se")


@pytest.mark.parametrize("column", ["r", "v", "v_se"])
def test_empty_required_cell(folder, column):
    set_cell(folder, 4, column, "")
    assert_csv_problem(folder, f"row 4, column {column}", f"empty cell; {column} is required")


def test_value_without_se_on_a_row(folder):
    set_cell(folder, 6, "dv_se", "")
    assert_csv_problem(
        folder, "row 6, column dv_se", "empty cell, but dv is given", "standard error"
    )


def test_se_without_value_on_a_row(folder):
    set_cell(folder, 5, "phi_se", "0.005")
    assert_csv_problem(folder, "row 5, column phi", "empty cell, but phi_se is given")


@pytest.mark.parametrize("r", ["0.10", "0.05", "0.27", "0.30"])
def test_r_outside_the_open_gap(folder, r):
    row = 2 if float(r) < 0.2 else 9
    set_cell(folder, row, "r", r)
    assert_csv_problem(
        folder,
        f"row {row}, column r",
        f"r = {float(r):g} m is outside the cell",
        "R_i = 0.1 m < r < R_o = 0.27 m",
    )


def test_r_unsorted(folder):
    set_cell(folder, 5, "r", "0.125")  # rows 3, 4 have r = 0.13, 0.15
    problem = assert_csv_problem(folder, "row 5, column r", "not larger than r = 0.15 m on row 4")
    assert "strictly increasing" in problem.message


def test_r_duplicate(folder):
    set_cell(folder, 3, "r", "0.1100")
    assert_csv_problem(folder, "row 3, column r", "r = 0.11 m is not larger than r = 0.11 m")


@pytest.mark.parametrize("v", ["0", "-0.001"])
def test_v_not_positive(folder, v):
    set_cell(folder, 8, "v", v)
    assert_csv_problem(folder, "row 8, column v", f"v = {float(v):g} m/s", "expected v > 0")


@pytest.mark.parametrize("column", ["v_se", "phi_se", "dv_se"])
@pytest.mark.parametrize("se", ["0", "-1e-3"])
def test_se_not_positive(folder, column, se):
    set_cell(folder, 2, column, se)
    assert_csv_problem(folder, f"row 2, column {column}", f"expected {column} > 0")


@pytest.mark.parametrize("phi", ["0", "1", "1.2", "-0.3"])
def test_phi_outside_unit_interval(folder, phi):
    set_cell(folder, 3, "phi", phi)
    assert_csv_problem(
        folder,
        "row 3, column phi",
        f"phi = {float(phi):g} is out of range",
        "expected 0 < phi < 1",
    )


@pytest.mark.parametrize(("column", "unit"), [("dv", "m/s"), ("tau", "Pa"), ("P", "Pa")])
def test_negative_fluctuation_or_stress(folder, column, unit):
    if column != "dv":
        add_columns(folder, column, f"{column}_se")
    set_cell(folder, 9, column, "-2")
    assert_csv_problem(
        folder, f"row 9, column {column}", f"{column} = -2 {unit}", f"expected {column} >= 0"
    )


def test_zero_fluctuation_and_stress_are_allowed(folder):
    add_columns(folder, "tau", "tau_se", ("0", "1"))
    add_columns(folder, "P", "P_se", ("0", "1"))
    set_cell(folder, 2, "dv", "0")
    ds = load_dataset(folder)
    assert ds.has("tau") and ds.has("P")


def test_no_data_rows(tmp_path):
    folder = make_dataset(tmp_path, rows=[])
    assert_csv_problem(folder, "file", "no data rows")


def test_empty_profiles_file(folder):
    (folder / "profiles.csv").write_text("")
    assert_csv_problem(folder, "file", "empty; expected a header line")


@pytest.mark.parametrize("column", ["r", "v", "v_se"])
def test_missing_required_column(tmp_path, column):
    header = [c for c in HEADER if c != column]
    rows = [
        [cell for c, cell in zip(HEADER, row, strict=True) if c != column]
        for row in default_rows()
    ]
    folder = make_dataset(tmp_path, header=header, rows=rows)
    assert_csv_problem(folder, "header", f"missing required column '{column}'")


def test_unknown_column(folder):
    add_columns(folder, "omega", "tau_se")
    problems = validate(folder)
    assert [p.location for p in problems] == ["header", "header"]
    assert "unknown column 'omega'; expected r, v, v_se" in problems[0].message
    assert "column 'tau_se' without 'tau'" in problems[1].message


def test_incomplete_column_pair(tmp_path):
    rows = [row[:4] + row[5:] for row in default_rows()]
    rows[3][3] = "0.6"
    folder = make_dataset(tmp_path, header=["r", "v", "v_se", "phi", "dv", "dv_se"], rows=rows)
    assert_csv_problem(folder, "header", "column 'phi' without 'phi_se'")


def test_duplicate_column(folder):
    add_columns(folder, "tau", "tau")
    problems = validate(folder)
    assert any(p.location == "header" and "duplicate column 'tau'" in p.message for p in problems)


def test_ragged_row(folder):
    edit(folder / "profiles.csv", "0.1300,", "0.1300,0.5,")
    assert_csv_problem(folder, "row 3", "8 fields; expected 7")


def test_header_whitespace_is_ignored(folder):
    edit(folder / "profiles.csv", "r,v,v_se", "r, v , v_se")
    assert validate(folder) == []


# --------------------------------------------------------------------------- files, folders


def test_missing_profiles(folder):
    (folder / "profiles.csv").unlink()
    problem = assert_csv_problem(folder, "file", "missing")
    assert "profiles.csv" in str(problem)


def test_missing_meta_still_checks_profiles(folder):
    (folder / "meta.toml").unlink()
    set_cell(folder, 4, "v", "abc")
    problems = validate(folder)
    assert [(p.file.name, p.location) for p in problems] == [
        ("meta.toml", "file"),
        ("profiles.csv", "row 4, column v"),
    ]
    assert "missing" in problems[0].message


def test_missing_folder_and_non_dataset_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    problems = validate([tmp_path / "nope", tmp_path / "empty"])
    assert [(p.file, p.location) for p in problems] == [
        (tmp_path / "nope", "path"),
        (tmp_path / "empty", "path"),
    ]
    assert "no such folder" in problems[0].message
    assert "not a dataset folder: no meta.toml or profiles.csv here or in its subfolders" in (
        problems[1].message
    )
    with pytest.raises(DatasetError, match="no such folder"):
        load_dataset(tmp_path / "nope")


def test_load_dataset_on_a_folder_of_datasets_hints_at_load_datasets(tmp_path):
    make_dataset(tmp_path / "data")
    with pytest.raises(DatasetError, match="use load_datasets"):
        load_dataset(tmp_path / "data")


def test_folder_expansion(tmp_path):
    data = tmp_path / "data"
    for name in ("zeta", "alpha", "mid"):
        make_dataset(data, name=name)
    (data / "notes").mkdir()  # not a dataset: skipped
    (data / "README.md").write_text("not a dataset")
    extra = make_dataset(tmp_path / "elsewhere", name="extra")

    assert [ds.name for ds in load_datasets(data)] == ["alpha", "mid", "zeta"]
    assert [ds.name for ds in load_datasets(str(data))] == ["alpha", "mid", "zeta"]
    names = [ds.name for ds in load_datasets([extra, data, data / "mid"])]
    assert names == ["extra", "alpha", "mid", "zeta"]  # order given, duplicates dropped
    assert validate([data, extra]) == []


def test_folder_expansion_reports_incomplete_subfolders(tmp_path):
    data = tmp_path / "data"
    make_dataset(data, name="good")
    broken = make_dataset(data, name="broken")
    (broken / "meta.toml").unlink()
    problems = validate(data)
    assert [(p.file, p.location) for p in problems] == [(broken / "meta.toml", "file")]
    with pytest.raises(DatasetError) as info:
        load_datasets(data)
    assert info.value.problems == problems


def test_duplicate_dataset_names(tmp_path):
    make_dataset(tmp_path / "a")
    second = make_dataset(tmp_path / "b")
    problem = only_problem_of(validate([tmp_path / "a", tmp_path / "b"]))
    assert problem.file == second / "meta.toml"
    assert problem.location == "dataset"
    assert f"dataset name '{NAME}' is also used by" in problem.message


# --------------------------------------------------------------------------- all at once


def test_every_problem_in_both_files_is_reported(folder):
    edit(folder / "meta.toml", "R_o = 0.27", "R_0 = 0.27")  # unknown key + missing R_o
    edit(folder / "meta.toml", "d = 0.0085", 'd = "thin"')
    edit(folder / "meta.toml", "ellipse = 1.0", "ellipse = 0.7")
    set_cell(folder, 3, "v", "abc")
    set_cell(folder, 5, "r", "0.12")
    set_cell(folder, 8, "v_se", "")
    set_cell(folder, 9, "phi", "1.5")

    expected = [
        ("meta.toml", "d"),
        ("meta.toml", "shape"),
        ("meta.toml", "cell.R_0"),
        ("meta.toml", "cell.R_o"),
        ("profiles.csv", "row 3, column v"),
        ("profiles.csv", "row 5, column r"),
        ("profiles.csv", "row 8, column v_se"),
        ("profiles.csv", "row 9, column phi"),
    ]
    problems = validate(folder)
    assert [(p.file.name, p.location) for p in problems] == expected

    with pytest.raises(DatasetError) as info:
        load_dataset(folder)
    error = info.value
    assert isinstance(error, ValueError)
    assert error.problems == problems
    lines = str(error).splitlines()
    assert lines == [f"{p.file}: {p.location}: {p.message}" for p in problems]
    assert lines[0] == f"{folder / 'meta.toml'}: d: expected a number [m], got string 'thin'"


def test_validate_does_not_modify_files(folder):
    set_cell(folder, 4, "v", "-1")  # an invalid dataset must not be "fixed" either
    before = {
        p: (p.read_bytes(), p.stat().st_mtime_ns) for p in folder.parent.rglob("*") if p.is_file()
    }
    assert validate(folder.parent) != []
    assert validate(folder) != []
    after = {
        p: (p.read_bytes(), p.stat().st_mtime_ns) for p in folder.parent.rglob("*") if p.is_file()
    }
    assert after == before


# --------------------------------------------------------------------------- content hash


def test_content_hash_is_stable(tmp_path, folder):
    digest = load_dataset(folder).content_hash()
    # the documented scheme: each file's name, length and bytes, meta.toml first
    expected = hashlib.sha256()
    for name in ("meta.toml", "profiles.csv"):
        data = (folder / name).read_bytes()
        expected.update(f"{name}\0{len(data)}\0".encode() + data)
    assert digest == expected.hexdigest()
    assert load_dataset(folder).content_hash() == digest

    # Independent of location and modification time: only the bytes count.
    copy = tmp_path / "elsewhere" / NAME
    shutil.copytree(folder, copy)
    (copy / "meta.toml").touch()
    assert load_dataset(copy).content_hash() == digest

    # Pinned definition: sha256 over "name\0length\0bytes" of meta.toml then profiles.csv.
    sha = hashlib.sha256()
    for name in ("meta.toml", "profiles.csv"):
        data = (folder / name).read_bytes()
        sha.update(f"{name}\0{len(data)}\0".encode() + data)
    assert digest == sha.hexdigest()


def test_content_hash_changes_with_any_byte(folder):
    digest = load_dataset(folder).content_hash()
    edit(folder / "meta.toml", 'note = "how it was made"', 'note = "how it was made."')
    assert load_dataset(folder).content_hash() != digest


# --------------------------------------------------------------------------- writing


def test_written_datasets_are_checked_first_and_appear_whole(folder, tmp_path):
    import tomllib

    ds = load_dataset(folder)
    meta = tomllib.loads(ds.files["meta.toml"].decode())
    target = tmp_path / "out" / NAME
    written = write_dataset(target, meta, ds.profiles, replace=False)
    assert sorted(p.name for p in target.parent.iterdir()) == [NAME]  # no temporary left
    assert load_dataset(target).files == written.files
    assert written.files == dataset_files(meta, ds.profiles)
    with pytest.raises(DatasetError, match="already exists"):
        write_dataset(target, meta, ds.profiles, replace=False)
    # in cm by mistake: refused with the format's own message, nothing written
    bad = tmp_path / "bad" / NAME
    meta["cell"] = {**meta["cell"], "R_o": meta["cell"]["R_o"] * 100}
    with pytest.raises(DatasetError, match=r"cell\.R_o"):
        write_dataset(bad, meta, ds.profiles)
    assert not bad.parent.exists() or not any(bad.parent.iterdir())


def test_rules_on_several_keys_are_reported_with_the_other_problems(folder):
    # each rule's own keys are valid, but a key beside them is not: every problem at once
    meta = folder / "meta.toml"
    edit(meta, "ellipse = 1.0", "circle = 50\npentagon = 50")  # out of range, sum to 100
    edit(meta, "tau_i_se = 120.0\n", "")  # tau_i without its se
    edit(meta, "P = 10000.0", 'P = "10000.0"')  # beside the pair in [stress]
    edit(meta, "d = 0.0085", "d = 0.05")  # more than a tenth of the 0.17 m gap
    edit(meta, "wall_speed = 0.011", 'wall_speed = "0.011"')  # beside R_i, R_o in [cell]
    problems = validate(folder)
    assert {p.file for p in problems} == {meta}
    assert sorted((p.location, p.message) for p in problems) == sorted(
        [
            ("shape.circle", "circle = 50; expected a number fraction 0 <= circle <= 1"),
            ("shape.pentagon", "pentagon = 50; expected a number fraction 0 <= pentagon <= 1"),
            ("shape", "number fractions sum to 100; expected 1 (tolerance 1e-06)"),
            (
                "stress.tau_i_se",
                "missing key 'tau_i_se' in [stress]: tau_i and tau_i_se must be given together",
            ),
            ("stress.P", "expected a number [Pa], got string '10000.0'"),
            (
                "d",
                "d = 0.05 m is larger than a tenth of the gap R_o - R_i = 0.17 m: is it in cm? "
                "expected metres",
            ),
            ("cell.wall_speed", "expected a number [m/s], got string '0.011'"),
        ]
    )

"""Checking profiles.csv: its header, each row's cells, their ranges and pairs, the order of r.

:func:`_check_profiles` parses the file's bytes and reports every problem, each at its
row and column (numbered as in the file: the header is row 1).
"""

from __future__ import annotations

import csv
import io
import math
import re

import numpy as np
import pandas as pd

from bayes_rheo.io._problems import META, _Report

_REQUIRED_COLUMNS = ("r", "v", "v_se")
_OPTIONAL_PAIRS = (("phi", "phi_se"), ("dv", "dv_se"), ("tau", "tau_se"), ("P", "P_se"))
_COLUMNS = _REQUIRED_COLUMNS + tuple(c for pair in _OPTIONAL_PAIRS for c in pair)
_SE_OF = {"v": "v_se", **dict(_OPTIONAL_PAIRS)}
_UNITS = {"r": "m", "v": "m/s", "phi": "", "dv": "m/s", "tau": "Pa", "P": "Pa"}
_UNITS.update({se: _UNITS[value] for value, se in _SE_OF.items()})
#: Allowed range of each column except ``r``: (test, text of the expected range).
_RANGES = {
    "v": (lambda x: x > 0, "v > 0"),
    "phi": (lambda x: 0 < x < 1, "0 < phi < 1"),
    "dv": (lambda x: x >= 0, "dv >= 0"),
    "tau": (lambda x: x >= 0, "tau >= 0"),
    "P": (lambda x: x >= 0, "P >= 0"),
}
_RANGES.update({se: (lambda x: x > 0, f"{se} > 0") for se in _SE_OF.values()})
_DECIMAL = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")


def _parse_number(text: str) -> tuple[float, str]:
    """Parse a decimal number; return it and an error message (empty if fine)."""
    if _DECIMAL.fullmatch(text):
        x = float(text)
        if math.isfinite(x):
            return x, ""
    elif text.lower().lstrip("+-") not in ("nan", "inf", "infinity"):
        return math.nan, f"{text!r} is not a number"
    return math.nan, f"{text!r} is not a finite number"


def _with_unit(column: str, x: float) -> str:
    unit = _UNITS[column]
    return f"{column} = {x:.6g}" + (f" {unit}" if unit else "")


_EXPECTED_COLUMNS = (
    f"expected {', '.join(_REQUIRED_COLUMNS)} and optionally the pairs "
    + ", ".join(f"{value}/{se}" for value, se in _OPTIONAL_PAIRS)
)


def _check_header(names: list[str], report: _Report) -> None:
    seen: set[str] = set()
    for name in names:
        if name not in _COLUMNS:
            report("header", f"unknown column {name!r}; {_EXPECTED_COLUMNS}")
        elif name in seen:
            report("header", f"duplicate column {name!r}")
        seen.add(name)
    for name in _REQUIRED_COLUMNS:
        if name not in seen:
            report("header", f"missing required column {name!r}; {_EXPECTED_COLUMNS}")
    for value, se in _OPTIONAL_PAIRS:
        if (value in seen) != (se in seen):
            present, missing = (value, se) if value in seen else (se, value)
            report(
                "header",
                f"column {present!r} without {missing!r}; a value and its standard error "
                "come as a pair",
            )


def _read_rows(text: str, report: _Report) -> list[tuple[int, list[str]]]:
    """Split CSV text into (line number, stripped fields), skipping blank lines."""
    reader = csv.reader(io.StringIO(text, newline=""))
    rows: list[tuple[int, list[str]]] = []
    try:
        for fields in reader:
            if len(fields) > 1 or (fields and fields[0].strip()):
                rows.append((reader.line_num, [f.strip() for f in fields]))
    except csv.Error as error:
        report(f"row {reader.line_num}", f"unreadable CSV: {error}")
    return rows


def _check_cell(name: str, text: str, location: str, report: _Report) -> float:
    """Parse and range-check one cell; return its value, NaN if empty or invalid."""
    if not text:
        if name in _REQUIRED_COLUMNS:
            report(location, f"empty cell; {name} is required on every row")
        return math.nan
    x, error = _parse_number(text)
    if error:
        if name not in _REQUIRED_COLUMNS:
            error += "; leave value and se empty if not measured"
        report(location, error)
    elif name in _RANGES and not _RANGES[name][0](x):
        report(location, f"{_with_unit(name, x)} is out of range; expected {_RANGES[name][1]}")
    return x


def _check_pairs(line: int, cells: dict[str, str], report: _Report) -> None:
    """Check that each optional value and its se are both given or both empty."""
    for value, se in _OPTIONAL_PAIRS:
        if value not in cells or se not in cells or bool(cells[value]) == bool(cells[se]):
            continue
        if cells[value]:
            report(
                f"row {line}, column {se}",
                f"empty cell, but {value} is given; expected a standard error for every "
                f"measured {value}",
            )
        else:
            report(
                f"row {line}, column {value}",
                f"empty cell, but {se} is given; leave both empty if {value} was not "
                "measured at this ring",
            )


def _check_profiles(
    data: bytes, cell: tuple[float, float] | None, report: _Report
) -> pd.DataFrame | None:
    """Parse and check profiles.csv; return the profiles if there was no problem.

    ``cell`` is ``(R_i, R_o)`` [m] from a valid meta.toml, or None to skip the check
    that every ring lies inside the cell.
    """
    n_before = len(report.problems)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        report("file", f"not UTF-8 text ({error.reason} at byte {error.start})")
        return None
    rows = _read_rows(text, report)
    if not rows:
        if len(report.problems) == n_before:
            report(
                "file", f"empty; expected a header line and one row per ring; {_EXPECTED_COLUMNS}"
            )
        return None

    (_, names), body = rows[0], rows[1:]
    _check_header(names, report)
    if not body:
        report("file", "no data rows; expected one row per ring below the header")
    columns: dict[str, int] = {}  # known column -> index of its first occurrence
    for i, name in enumerate(names):
        if name in _COLUMNS:
            columns.setdefault(name, i)
    values: dict[str, list[float]] = {name: [] for name in columns}
    previous: tuple[float, int] | None = None  # last valid r [m] and its row
    for line, fields in body:
        if len(fields) != len(names):
            report(f"row {line}", f"{len(fields)} fields; expected {len(names)}, one per column")
            continue
        cells = {name: fields[i] for name, i in columns.items()}
        for name, cell_text in cells.items():
            values[name].append(_check_cell(name, cell_text, f"row {line}, column {name}", report))
        _check_pairs(line, cells, report)

        r = values["r"][-1] if "r" in values else math.nan
        if math.isnan(r):
            continue
        if cell is not None and not cell[0] < r < cell[1]:
            report(
                f"row {line}, column r",
                f"r = {r:.6g} m is outside the cell; expected R_i = {cell[0]:.6g} m < r < "
                f"R_o = {cell[1]:.6g} m (from {META})",
            )
        if previous is not None and r <= previous[0]:
            report(
                f"row {line}, column r",
                f"r = {r:.6g} m is not larger than r = {previous[0]:.6g} m on row "
                f"{previous[1]}; expected rows sorted by strictly increasing r (no duplicates)",
            )
        previous = (r, line)

    if len(report.problems) > n_before:
        return None
    return pd.DataFrame({name: np.array(values[name], dtype=float) for name in names})

"""Dataset format: loading and validating ``data/<dataset>/`` folders.

A dataset is a folder named after the dataset, holding two files (SI units throughout).

``meta.toml``
    Top-level keys ``dataset``, ``particle`` (datasets with the same particle share
    ``mu_s``, ``A`` and ``b``), ``material``, ``d`` [m] and ``rho`` [kg/m^3], then the
    tables ``[shape]`` (number fractions by shape name, summing to 1), ``[cell]``
    (``R_i``, ``R_o`` [m], ``wall_speed`` [m/s]), ``[stress]`` (``P``, ``P_se`` and the
    optional pairs ``tau_i``, ``tau_i_se`` and ``tau_o``, ``tau_o_se`` [Pa]), the optional
    ``[slow_run]`` (``mu_s``, ``mu_s_se``) and the optional ``[provenance]`` (``synthetic``,
    ``note`` and, for synthetic data only, the free-form ``[provenance.truth]``), and the
    optional ``[tracking]`` that ``bayes-rheo profiles`` writes (``floor`` [m/s], the
    smallest speed the particle tracking resolves, which centres the likelihood's
    tracking floor; ``positional_noise`` [m], ``frame_rate``, ``frames``,
    ``block_frames``, ``ring_width`` [m], ``ring_start`` [m] (the first ring's inner
    edge), ``linked``, ``source``).
    Unknown keys are errors everywhere except inside ``[provenance.truth]``.
``profiles.csv``
    One row per ring, sorted by strictly increasing ``r``. Columns ``r`` [m], ``v`` [m/s]
    and ``v_se`` [m/s] are required; ``phi``, ``dv`` [m/s], ``tau`` [Pa] and ``P`` [Pa]
    are optional, each together with its ``*_se`` column. In optional columns a value
    and its standard error may be left empty together ("not measured at this ring").

Every problem in both files is collected before anything is raised, and each names the
file, the key or CSV row (numbered as in the file: the header is row 1) and what was
expected. :func:`validate` returns the problems; :func:`load_dataset` and
:func:`load_datasets` raise them all at once as a :class:`DatasetError`.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
import os
import re
import shutil
import tempfile
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from bayes_rheo.errors import InputError
from bayes_rheo.io._atomic import atomic_path, file_mode
from bayes_rheo.io.toml_text import to_toml

META = "meta.toml"
PROFILES = "profiles.csv"

#: How profiles.csv writes its numbers (seven significant digits).
FLOAT_FORMAT = "%.6e"

#: Largest plausible cell radius [m]; larger radii are most likely given in cm.
MAX_RADIUS = 5.0
#: Tolerance on the sum of the shape number fractions.
SHAPE_SUM_TOLERANCE = 1e-6

PathLike = str | os.PathLike[str]


# --------------------------------------------------------------------------- problems


@dataclass(frozen=True)
class Problem:
    """One problem found in a dataset file.

    Attributes
    ----------
    file : Path
        The file (or folder) the problem is in.
    location : str
        Where in the file: a key such as ``cell.R_o``, ``row 7, column v``, ``header``,
        ``line 3`` (TOML syntax), ``file`` or ``path``.
    message : str
        What is wrong and what was expected.
    """

    file: Path
    location: str
    message: str

    def __str__(self) -> str:
        return f"{self.file}: {self.location}: {self.message}"


class DatasetError(InputError, ValueError):
    """A dataset failed validation; ``str()`` lists every problem, one per line.

    Parameters
    ----------
    problems : iterable of Problem
        All problems found.

    Attributes
    ----------
    problems : list of Problem
        All problems found.
    """

    def __init__(self, problems: Iterable[Problem]):
        self.problems = list(problems)
        super().__init__("\n".join(str(p) for p in self.problems))


def data_error(file: Path, location: str, message: str) -> DatasetError:
    """Return a :class:`DatasetError` with one problem."""
    return DatasetError([Problem(Path(file), location, message)])


class _Report:
    """Collects the problems of one file."""

    def __init__(self, file: Path):
        self.file = file
        self.problems: list[Problem] = []

    def __call__(self, location: str, message: str) -> None:
        self.problems.append(Problem(self.file, location, message))


# --------------------------------------------------------------------------- dataset


@dataclass(frozen=True, eq=False, kw_only=True)
class Dataset:
    """One validated dataset, as loaded by :func:`load_dataset`.

    Datasets compare by identity; use :meth:`content_hash` to compare contents.

    Attributes
    ----------
    name : str
        Dataset name, ``dataset`` in meta.toml (equal to the folder name).
    particle : str
        Particle type; datasets with the same particle share ``mu_s``, ``A`` and ``b``.
    material : str
        Grain material.
    d : float
        Mean grain diameter [m].
    rho : float
        Grain density [kg/m^3].
    shape : dict of str to float
        Number fraction of each grain shape [-]; the fractions sum to 1.
    R_i, R_o : float
        Inner and outer radius of the annular cell [m].
    wall_speed : float
        Speed of the driven inner wall, set by the motor [m/s].
    P, P_se : float
        Confining pressure and its standard error [Pa].
    tau_i, tau_i_se : float or None
        Inner-wall shear stress (from the torque) and its standard error [Pa].
    tau_o, tau_o_se : float or None
        Outer-wall shear stress (from the leaf springs) and its standard error [Pa].
    slow_mu_s, slow_mu_s_se : float or None
        Static friction coefficient ``tau_i / P`` from a very slow run, and its
        standard error [-].
    synthetic : bool
        Whether the data were generated by the simulator.
    note : str
        Free-text provenance note.
    truth : dict
        Generating values of a synthetic dataset (free-form; empty otherwise).
    tracking_floor : float or None
        The smallest speed the particle tracking resolves [m/s] (``[tracking] floor``,
        written by ``bayes-rheo profiles``); the likelihood's tracking floor is centred
        on it, or on the smallest ``v_se`` where it is not given.
    path : Path
        The dataset folder.
    profiles : pandas.DataFrame
        One row per ring in file order (strictly increasing ``r``), float columns as in
        profiles.csv; NaN marks a quantity not measured at that ring.
    files : dict of str to bytes
        The bytes of ``meta.toml`` and ``profiles.csv`` as read and validated: what a
        result stores of the data it was fitted to, and what :meth:`content_hash` is of.
    """

    name: str
    particle: str
    material: str
    d: float
    rho: float
    shape: dict[str, float]
    R_i: float
    R_o: float
    wall_speed: float
    P: float
    P_se: float
    tau_i: float | None
    tau_i_se: float | None
    tau_o: float | None
    tau_o_se: float | None
    slow_mu_s: float | None
    slow_mu_s_se: float | None
    synthetic: bool
    note: str
    truth: dict[str, Any]
    tracking_floor: float | None
    path: Path
    profiles: pd.DataFrame = field(repr=False)
    files: dict[str, bytes] = field(repr=False)

    @property
    def r(self) -> np.ndarray:
        """Ring radii [m]."""
        return self.profiles["r"].to_numpy(dtype=float)

    @property
    def v(self) -> np.ndarray:
        """Azimuthal speed at each ring [m/s]."""
        return self.profiles["v"].to_numpy(dtype=float)

    @property
    def v_se(self) -> np.ndarray:
        """Standard error of the speed at each ring [m/s]."""
        return self.profiles["v_se"].to_numpy(dtype=float)

    def has(self, column: str) -> bool:
        """Whether a profile column is present with at least one finite value.

        Parameters
        ----------
        column : str
            Column name, e.g. ``"phi"``.

        Returns
        -------
        bool
            True if ``column`` is in profiles.csv and measured at one ring or more.
        """
        if column not in self.profiles.columns:
            return False
        return bool(np.isfinite(self.profiles[column].to_numpy(dtype=float)).any())

    def content_hash(self) -> str:
        """SHA-256 of the raw bytes of meta.toml and profiles.csv, as loaded.

        The hash covers the file names, lengths and bytes only (not the folder path or
        modification times), so it is the same on every machine.

        Returns
        -------
        str
            Hexadecimal digest; empty for a dataset that holds no files (a resample).
        """
        if not self.files:
            return ""
        digest = hashlib.sha256()
        for name in (META, PROFILES):
            data = self.files[name]
            digest.update(f"{name}\0{len(data)}\0".encode())
            digest.update(data)
        return digest.hexdigest()


# --------------------------------------------------------------------------- meta.toml


class _Key(NamedTuple):
    kind: str  # "number", "string", "boolean" or "table"
    required: bool = True
    unit: str = ""


_NUMBER, _STRING, _BOOLEAN, _TABLE = "number", "string", "boolean", "table"

#: Allowed keys of each table ("" is the top level). ``shape`` (shape name -> number
#: fraction) and ``provenance.truth`` (free-form) have no fixed keys.
_META_SCHEMA: dict[str, dict[str, _Key]] = {
    "": {
        "dataset": _Key(_STRING),
        "particle": _Key(_STRING),
        "material": _Key(_STRING),
        "d": _Key(_NUMBER, unit="m"),
        "rho": _Key(_NUMBER, unit="kg/m^3"),
        "shape": _Key(_TABLE),
        "cell": _Key(_TABLE),
        "stress": _Key(_TABLE),
        "slow_run": _Key(_TABLE, required=False),
        "provenance": _Key(_TABLE, required=False),
        "tracking": _Key(_TABLE, required=False),
    },
    "cell": {
        "R_i": _Key(_NUMBER, unit="m"),
        "R_o": _Key(_NUMBER, unit="m"),
        "wall_speed": _Key(_NUMBER, unit="m/s"),
    },
    "stress": {
        "P": _Key(_NUMBER, unit="Pa"),
        "P_se": _Key(_NUMBER, unit="Pa"),
        "tau_i": _Key(_NUMBER, required=False, unit="Pa"),
        "tau_i_se": _Key(_NUMBER, required=False, unit="Pa"),
        "tau_o": _Key(_NUMBER, required=False, unit="Pa"),
        "tau_o_se": _Key(_NUMBER, required=False, unit="Pa"),
    },
    "slow_run": {"mu_s": _Key(_NUMBER), "mu_s_se": _Key(_NUMBER)},
    "provenance": {
        "synthetic": _Key(_BOOLEAN, required=False),
        "note": _Key(_STRING, required=False),
        "truth": _Key(_TABLE, required=False),
    },
    # written by ``bayes-rheo profiles`` (bayes_rheo.tracks): how the profile was made
    "tracking": {
        "floor": _Key(_NUMBER, required=False, unit="m/s"),
        "positional_noise": _Key(_NUMBER, required=False, unit="m"),
        "frame_rate": _Key(_NUMBER, required=False, unit="1/s"),
        "frames": _Key(_NUMBER, required=False),
        "block_frames": _Key(_NUMBER, required=False),
        "ring_width": _Key(_NUMBER, required=False, unit="m"),
        "ring_start": _Key(_NUMBER, required=False, unit="m"),
        "linked": _Key(_BOOLEAN, required=False),
        "source": _Key(_STRING, required=False),
    },
}
#: Optional keys that must be given together.
_META_PAIRS = {"stress": (("tau_i", "tau_i_se"), ("tau_o", "tau_o_se"))}
#: Keys that must be > 0, and keys that must be >= 0.
_POSITIVE = (
    "d",
    "rho",
    "cell.R_i",
    "cell.R_o",
    "cell.wall_speed",
    "stress.P",
    "stress.P_se",
    "stress.tau_i_se",
    "stress.tau_o_se",
    "slow_run.mu_s",
    "slow_run.mu_s_se",
    "tracking.floor",
    "tracking.positional_noise",
    "tracking.frame_rate",
    "tracking.frames",
    "tracking.block_frames",
    "tracking.ring_width",
)
_NON_NEGATIVE = ("stress.tau_i", "stress.tau_o")
_SHAPE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")


def _spec(location: str) -> _Key:
    table, _, key = location.rpartition(".")
    return _META_SCHEMA[table][key]


def _show(location: str, value: float) -> str:
    """Format ``key = value unit`` for messages, e.g. ``d = 0.0085 m``."""
    key, unit = location.rpartition(".")[2], _spec(location).unit
    return f"{key} = {value:.6g}" + (f" {unit}" if unit else "")


def _toml_type(value: Any) -> str:
    if isinstance(value, bool):
        return _BOOLEAN
    if isinstance(value, int | float):
        return _NUMBER
    if isinstance(value, str):
        return _STRING
    if isinstance(value, dict):
        return _TABLE
    if isinstance(value, list):
        return "array"
    return "date/time"


def _check_value(value: Any, key: _Key, location: str, report: _Report) -> Any:
    """Return the value (numbers as float) if it has the right type, else None."""
    got = _toml_type(value)
    if got != key.kind:
        unit = f" [{key.unit}]" if key.unit else ""
        if got == _BOOLEAN:
            got += f" {str(value).lower()}"
        elif got in (_NUMBER, _STRING):
            got += f" {value!r}"
        report(location, f"expected a {key.kind}{unit}, got {got}")
        return None
    if key.kind == _NUMBER:
        if not math.isfinite(value):
            report(location, f"{location.rpartition('.')[2]} = {value} is not a finite number")
            return None
        return float(value)
    if key.kind == _STRING and not value.strip():
        report(location, "expected a non-empty string")
        return None
    return value


def _check_table(
    table: dict[str, Any], name: str, values: dict[str, Any], report: _Report
) -> None:
    """Check the keys and types of one table into ``values`` (dotted key -> value)."""
    schema = _META_SCHEMA[name]
    where = f"[{name}]" if name else "the top level"
    expected = ", ".join(schema)
    for key, value in table.items():
        if key not in schema:
            what = f"table [{key}]" if not name and isinstance(value, dict) else f"key '{key}'"
            report(_join(name, key), f"unknown {what} in {where}; expected one of {expected}")
    paired = {k for pair in _META_PAIRS.get(name, ()) for k in pair}
    for key, spec in schema.items():
        location = _join(name, key)
        if key not in table:
            if spec.required and key not in paired:
                if spec.kind == _TABLE:
                    report(location, f"missing required table [{location}]")
                elif name:
                    report(location, f"missing required key '{key}' in {where}")
                else:
                    report(
                        location,
                        f"missing required key '{key}' at the top level; expected it "
                        "before the first [table] header",
                    )
            continue
        value = _check_value(table[key], spec, location, report)
        if value is None:
            continue
        if location in _META_SCHEMA:
            _check_table(value, location, values, report)
        elif location == "shape":
            shape = _check_shape(value, report)
            if shape is not None:
                values[location] = shape
        else:
            values[location] = value
    for a, b in _META_PAIRS.get(name, ()):
        if (a in table) != (b in table):
            missing = b if a in table else a
            report(
                _join(name, missing),
                f"missing key '{missing}' in {where}: {a} and {b} must be given together",
            )


def _join(table: str, key: str) -> str:
    return f"{table}.{key}" if table else key


def _check_shape(table: dict[str, Any], report: _Report) -> dict[str, float] | None:
    """Check the shape number fractions; return them if all are valid."""
    if not table:
        report("shape", "[shape] is empty; expected number fractions, e.g. ellipse = 1.0")
        return None
    fractions: dict[str, float] = {}
    valid = True
    for name, value in table.items():
        location = f"shape.{name}"
        if not _SHAPE_NAME.fullmatch(name):
            report(location, f"shape name {name!r} is not an identifier")
            valid = False
        x = _check_value(value, _Key(_NUMBER), location, report)
        if x is None:
            valid = False
            continue
        if not 0 <= x <= 1:
            report(location, f"{name} = {x:.6g}; expected a number fraction 0 <= {name} <= 1")
            valid = False
        fractions[name] = x
    if len(fractions) == len(table):
        total = sum(fractions.values())
        if abs(total - 1) > SHAPE_SUM_TOLERANCE:
            report(
                "shape",
                f"number fractions sum to {total:.6g}; expected 1 "
                f"(tolerance {SHAPE_SUM_TOLERANCE:g})",
            )
            valid = False
    return fractions if valid else None


def _check_meta_values(values: dict[str, Any], folder: Path, report: _Report) -> None:
    """Range and unit checks; invalid values are removed from ``values``."""

    def reject(location: str, message: str) -> None:
        report(location, message)
        values.pop(location, None)

    name = values.get("dataset")
    folder_name = folder.resolve().name
    if name is not None and name != folder_name:
        reject(
            "dataset",
            f"dataset = {name!r} does not match the folder name {folder_name!r}; "
            "expected the folder to be data/<dataset>/",
        )
    for location in _POSITIVE:
        x = values.get(location)
        if x is not None and x <= 0:
            key = location.rpartition(".")[2]
            reject(location, f"{_show(location, x)} is not positive; expected {key} > 0")
    for location in _NON_NEGATIVE:
        x = values.get(location)
        if x is not None and x < 0:
            key = location.rpartition(".")[2]
            reject(location, f"{_show(location, x)} is negative; expected {key} >= 0")

    for location in ("cell.R_i", "cell.R_o"):
        x = values.get(location)
        if x is not None and x > MAX_RADIUS:
            reject(
                location,
                f"{_show(location, x)} is larger than {MAX_RADIUS:g} m: is it in cm? "
                "expected metres",
            )
    R_i, R_o, d = values.get("cell.R_i"), values.get("cell.R_o"), values.get("d")
    if R_i is not None and R_o is not None:
        if R_o <= R_i:
            reject(
                "cell.R_o",
                f"R_o = {R_o:.6g} m is not larger than R_i = {R_i:.6g} m: is one of them in "
                "cm? expected R_i < R_o in metres",
            )
        elif d is not None and d > (R_o - R_i) / 10:
            reject(
                "d",
                f"d = {d:.6g} m is larger than a tenth of the gap R_o - R_i = "
                f"{R_o - R_i:.6g} m: is it in cm? expected metres",
            )
    if "provenance.truth" in values and not values.get("provenance.synthetic", False):
        reject(
            "provenance.truth",
            "[provenance.truth] is only allowed for synthetic data; expected "
            "synthetic = true in [provenance]",
        )


def _check_meta(data: bytes, folder: Path, report: _Report) -> dict[str, Any]:
    """Parse and check meta.toml; return the valid values by dotted key."""
    try:
        document = tomllib.loads(data.decode("utf-8-sig"))
    except UnicodeDecodeError as error:
        report("file", f"not UTF-8 text ({error.reason} at byte {error.start})")
        return {}
    except tomllib.TOMLDecodeError as error:
        line = re.search(r"at line (\d+)", str(error))
        report(f"line {line[1]}" if line else "end of file", f"invalid TOML: {error}")
        return {}
    values: dict[str, Any] = {}
    _check_table(document, "", values, report)
    _check_meta_values(values, folder, report)
    return values


def check_meta_document(document: dict[str, Any], file: Path) -> tuple[dict[str, Any], list]:
    """Check a parsed meta.toml document that lives in another file (a tracks cell file).

    The checks of ``meta.toml`` but the dataset-name-equals-folder rule, with every
    problem naming ``file``. Returns the valid values by dotted key and the problems.
    """
    report = _Report(Path(file))
    values: dict[str, Any] = {}
    _check_table(document, "", values, report)
    name = values.get("dataset")
    # the folder check does not apply: the dataset folder is written from the name
    _check_meta_values(values, Path(file).parent / str(name or ""), report)
    return values, report.problems


# --------------------------------------------------------------------------- profiles.csv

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


# --------------------------------------------------------------------------- folders


def _read(file: Path, report: _Report) -> bytes | None:
    if not file.is_file():
        report("file", f"missing; every dataset folder needs {META} and {PROFILES}")
        return None
    try:
        return file.read_bytes()
    except OSError as error:
        report("file", f"cannot be read: {error.strerror}")
        return None


def _is_dataset_folder(folder: Path) -> bool:
    return (folder / META).is_file() or (folder / PROFILES).is_file()


def _dataset_subfolders(folder: Path) -> list[Path]:
    subfolders = (p for p in folder.iterdir() if p.is_dir() and _is_dataset_folder(p))
    return sorted(subfolders, key=lambda p: p.name)


def _as_folder(path: PathLike) -> Path:
    """Return the dataset folder of ``path``, which may also name one of its two files."""
    path = Path(path)
    if path.name in (META, PROFILES) and path.is_file():
        return path.parent
    return path


def _inspect(folder: Path) -> tuple[Dataset | None, list[Problem]]:
    """Check one dataset folder; return the dataset (None on problems) and the problems."""
    if not folder.is_dir():
        what = "not a folder" if folder.exists() else "no such folder"
        return None, [Problem(folder, "path", f"{what}; expected a dataset folder")]
    if not _is_dataset_folder(folder):
        message = f"not a dataset folder: no {META} or {PROFILES}"
        if _dataset_subfolders(folder):
            message += " (it holds dataset folders: use load_datasets to load them all)"
        else:
            message += " here or in its subfolders"
        return None, [Problem(folder, "path", message)]

    meta_report, profiles_report = _Report(folder / META), _Report(folder / PROFILES)
    files = {META: _read(folder / META, meta_report)}
    files[PROFILES] = _read(folder / PROFILES, profiles_report)
    return _parse(folder, files, meta_report, profiles_report)


def _parse(
    folder: Path, files: dict[str, bytes | None], meta_report: _Report, profiles_report: _Report
) -> tuple[Dataset | None, list[Problem]]:
    """Check the two files' bytes; return the dataset (None on problems) and the problems.

    Where a file could not be read (None), the other is still checked and its problems
    returned.
    """
    meta_bytes, profiles_bytes = files[META], files[PROFILES]
    values = _check_meta(meta_bytes, folder, meta_report) if meta_bytes is not None else {}
    radii = values.get("cell.R_i"), values.get("cell.R_o")
    cell = radii if None not in radii else None
    profiles = None
    if profiles_bytes is not None:
        profiles = _check_profiles(profiles_bytes, cell, profiles_report)
    problems = meta_report.problems + profiles_report.problems
    if problems or meta_bytes is None or profiles_bytes is None or profiles is None:
        return None, problems
    dataset = Dataset(
        name=values["dataset"],
        particle=values["particle"],
        material=values["material"],
        d=values["d"],
        rho=values["rho"],
        shape=values["shape"],
        R_i=values["cell.R_i"],
        R_o=values["cell.R_o"],
        wall_speed=values["cell.wall_speed"],
        P=values["stress.P"],
        P_se=values["stress.P_se"],
        tau_i=values.get("stress.tau_i"),
        tau_i_se=values.get("stress.tau_i_se"),
        tau_o=values.get("stress.tau_o"),
        tau_o_se=values.get("stress.tau_o_se"),
        slow_mu_s=values.get("slow_run.mu_s"),
        slow_mu_s_se=values.get("slow_run.mu_s_se"),
        synthetic=values.get("provenance.synthetic", False),
        note=values.get("provenance.note", ""),
        truth=values.get("provenance.truth", {}),
        tracking_floor=values.get("tracking.floor"),
        path=folder,
        profiles=profiles,
        files={META: meta_bytes, PROFILES: profiles_bytes},
    )
    return dataset, []


def dataset_from_files(folder: PathLike, files: dict[str, bytes]) -> Dataset:
    """Validate a dataset given its two files' bytes (as a result stores them).

    Parameters
    ----------
    folder : path-like
        The folder the files are named by in messages (its name must be the dataset's).
    files : dict
        ``{"meta.toml": bytes, "profiles.csv": bytes}``.

    Returns
    -------
    Dataset

    Raises
    ------
    DatasetError
        Listing every problem, as :func:`load_dataset` does.
    """
    folder = Path(folder)
    missing = [name for name in (META, PROFILES) if name not in files]
    if missing:
        raise data_error(folder, "file", f"{', '.join(missing)} missing")
    dataset, problems = _parse(
        folder, dict(files), _Report(folder / META), _Report(folder / PROFILES)
    )
    if problems:
        raise DatasetError(problems)
    assert dataset is not None
    return dataset


def _expand(paths: PathLike | Iterable[PathLike]) -> list[Path]:
    """List the dataset folders named by ``paths``, expanding folders of datasets."""
    if isinstance(paths, str | os.PathLike):
        paths = [paths]
    folders: dict[Path, Path] = {}  # resolved -> as given; the first occurrence wins
    for path in map(_as_folder, paths):
        subfolders = (
            [] if _is_dataset_folder(path) or not path.is_dir() else _dataset_subfolders(path)
        )
        for folder in subfolders or [path]:  # _inspect reports paths that are no dataset
            folders.setdefault(folder.resolve(), folder)
    return list(folders.values())


def _inspect_all(paths: PathLike | Iterable[PathLike]) -> tuple[list[Dataset], list[Problem]]:
    problems: list[Problem] = []
    datasets: list[Dataset] = []
    by_name: dict[str, Path] = {}
    for folder in _expand(paths):
        dataset, found = _inspect(folder)
        problems.extend(found)
        if dataset is None:
            continue
        if dataset.name in by_name:
            problems.append(
                Problem(
                    folder / META,
                    "dataset",
                    f"dataset name {dataset.name!r} is also used by {by_name[dataset.name]}; "
                    "expected unique names",
                )
            )
        by_name[dataset.name] = folder
        datasets.append(dataset)
    return datasets, problems


# --------------------------------------------------------------------------- public API


def load_dataset(path: PathLike) -> Dataset:
    """Load and validate one dataset folder.

    Parameters
    ----------
    path : str or path-like
        The dataset folder (or its meta.toml or profiles.csv).

    Returns
    -------
    Dataset
        The validated dataset.

    Raises
    ------
    DatasetError
        Listing every problem found in meta.toml and profiles.csv.
    """
    dataset, problems = _inspect(_as_folder(path))
    if problems:
        raise DatasetError(problems)
    assert dataset is not None
    return dataset


def load_datasets(paths: PathLike | Iterable[PathLike]) -> list[Dataset]:
    """Load and validate several datasets.

    Parameters
    ----------
    paths : path-like or iterable of path-like
        Dataset folders, or folders of dataset folders (such as ``data/``), which expand
        to their subfolders holding a meta.toml or profiles.csv, sorted by name.

    Returns
    -------
    list of Dataset
        The datasets in the order given (expanded folders sorted by name).

    Raises
    ------
    DatasetError
        Listing every problem in every dataset, including duplicate dataset names.
    """
    datasets, problems = _inspect_all(paths)
    if problems:
        raise DatasetError(problems)
    return datasets


def validate(paths: PathLike | Iterable[PathLike]) -> list[Problem]:
    """Check datasets without loading them for use; the files are only read.

    Parameters
    ----------
    paths : path-like or iterable of path-like
        As for :func:`load_datasets`.

    Returns
    -------
    list of Problem
        Every problem found, empty if all datasets are valid.
    """
    return _inspect_all(paths)[1]


# --------------------------------------------------------------------------- writing


def dataset_files(meta: dict[str, Any], profiles: pd.DataFrame) -> dict[str, bytes]:
    """Return the two files of a dataset as the format writes them (not yet checked).

    Parameters
    ----------
    meta : dict
        The ``meta.toml`` document (nested tables as dicts).
    profiles : pandas.DataFrame
        One row per ring, the columns of ``profiles.csv``.

    Returns
    -------
    dict
        ``{"meta.toml": bytes, "profiles.csv": bytes}``; numbers in profiles.csv as
        :data:`FLOAT_FORMAT`.
    """
    table = profiles.to_csv(index=False, float_format=FLOAT_FORMAT, lineterminator="\n")
    return {META: to_toml(meta).encode("utf-8"), PROFILES: table.encode("utf-8")}


def write_dataset(
    folder: PathLike, meta: dict[str, Any], profiles: pd.DataFrame, *, replace: bool = True
) -> Dataset:
    """Check a dataset and write its folder; return it as loaded.

    The files are validated before anything is written (:func:`dataset_from_files`: a
    :class:`DatasetError` names every problem, and nothing reaches disk), then each is
    written beside its target and renamed over it, so a reader never sees a
    half-written file; a new folder appears with both files at once.

    Parameters
    ----------
    folder : path-like
        The dataset folder, named after the dataset (created if missing).
    meta, profiles
        As for :func:`dataset_files`.
    replace : bool
        Whether an existing folder's files may be replaced; if not, an existing folder
        is an error.

    Returns
    -------
    Dataset
    """
    folder = Path(folder)
    files = dataset_files(meta, profiles)
    dataset = dataset_from_files(folder, files)
    if folder.exists() and not replace:
        raise data_error(
            folder, "path", "already exists; expected a new folder (nothing is overwritten)"
        )
    if folder.exists():
        for name, data in files.items():
            with atomic_path(folder / name) as tmp:
                tmp.write_bytes(data)
        return dataset
    # a new folder appears whole: built beside its place under a temporary name
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}."))
    try:
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        os.chmod(tmp, file_mode() | 0o111)
        os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dataset

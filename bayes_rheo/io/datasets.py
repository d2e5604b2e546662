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
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Self, get_args, get_origin

import numpy as np
import pandas as pd
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    ValidatorFunctionWrapHandler,
    WrapValidator,
    field_validator,
    model_validator,
)
from pydantic.fields import FieldInfo
from pydantic_core import ErrorDetails, InitErrorDetails, PydanticCustomError
from pydantic_core.core_schema import ErrorType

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
        return files_hash(self.files) if self.files else ""


def files_hash(files: Mapping[str, bytes]) -> str:
    """SHA-256 of a dataset's two files: each file's name, length and bytes, in order.

    The hash of :meth:`Dataset.content_hash`, and of a result's stored copy of the files.
    """
    digest = hashlib.sha256()
    for name in (META, PROFILES):
        data = files[name]
        digest.update(f"{name}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()


# --------------------------------------------------------------------------- meta.toml
#
# One pydantic model per table; number keys declare their unit and range. Pydantic
# reports each problem as an error type, a location and the value found, and
# :func:`_problem_of` words it as the format does. The other rules raise their own message
# from a validator: a rule on one key, or relating a key to an earlier key of its table
# (R_o to R_i, truth to synthetic), sees the earlier key only if it passed.
#
# The rules on a whole table (the shape fractions' sum, the wall-stress pairs, d against
# the gap) are wrap validators: an "after" validator would run only once all the rest of
# its table (for d, the document) is valid, but every problem is to be reported at once.
# So each validates its table first (:func:`_run`), checks its rule on the input's keys
# that passed, and raises pydantic's errors and its own together (:func:`_result`).

_SHAPE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")


def _problem(message: str, kind: str = "meta") -> PydanticCustomError:
    """Return a problem worded ``message`` (of error type ``kind``)."""
    return PydanticCustomError(kind, message)


def _run(handler: ValidatorFunctionWrapHandler, data: Any) -> tuple[Any, list[ErrorDetails]]:
    """Validate ``data`` with pydantic's ``handler``: the value (None on errors), the errors."""
    try:
        return handler(data), []
    except ValidationError as error:
        return None, error.errors()


#: Pydantic's own error types; any other is one of this module's, a PydanticCustomError.
_PYDANTIC_ERRORS = frozenset(get_args(ErrorType))


def _again(error: ErrorDetails) -> InitErrorDetails:
    """Return a caught error as it can be raised again (this module's own by its message)."""
    if error["type"] in _PYDANTIC_ERRORS:
        return error
    return {**error, "type": _problem(error["msg"], error["type"])}


def _result(value: Any, errors: list[ErrorDetails], problems: dict[str, str]) -> Any:
    """Return the validated value, or raise pydantic's errors and a rule's problems at once.

    ``problems`` maps a key of the table to its message; the key ``""`` is the table.
    """
    if not errors and not problems:
        return value
    found: list[InitErrorDetails] = [
        {"type": _problem(text), "loc": (key,) if key else (), "input": None}
        for key, text in problems.items()
    ]
    raise ValidationError.from_exception_data("meta.toml", [*map(_again, errors), *found])


def _number(unit: str = "", default: Any = ..., **rules: Any) -> Any:
    """Declare a number key: its unit (in messages and the JSON schema), default, range."""
    return Field(default, json_schema_extra={"unit": unit}, **rules)


def _non_empty(text: str) -> str:
    if not text.strip():
        raise _problem("expected a non-empty string")
    return text


def _identifier(name: str) -> str:
    if not _SHAPE_NAME.fullmatch(name):
        raise _problem(f"shape name {name!r} is not an identifier")
    return name


def _fraction(x: float) -> float:
    if not 0 <= x <= 1:
        raise PydanticCustomError("fraction", "not a number fraction")  # see _WORDS
    return x


def _sums_to_one(shape: Any, handler: ValidatorFunctionWrapHandler) -> dict[str, float]:
    fractions, errors = _run(handler, shape)
    problems = {}
    if isinstance(shape, dict) and not shape:
        problems[""] = "[shape] is empty; expected number fractions, e.g. ellipse = 1.0"
    # the sum needs every fraction to be a number; one out of range or badly named counts
    elif isinstance(shape, dict) and all(
        error["type"] == "fraction" or error["loc"][-1] == "[key]" for error in errors
    ):
        total = sum(shape.values())
        if abs(total - 1) > SHAPE_SUM_TOLERANCE:
            problems[""] = (
                f"number fractions sum to {total:.6g}; expected 1 "
                f"(tolerance {SHAPE_SUM_TOLERANCE:g})"
            )
    return _result(fractions, errors, problems)


_Text = Annotated[str, AfterValidator(_non_empty)]
_ShapeName = Annotated[str, AfterValidator(_identifier)]
_Fraction = Annotated[float, AfterValidator(_fraction)]


class _Table(BaseModel):
    """A meta.toml table: unknown keys are errors, and no value is converted."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class _Cell(_Table):
    """``[cell]``: the annular cell."""

    R_i: float = _number("m", gt=0)
    R_o: float = _number("m", gt=0)
    wall_speed: float = _number("m/s", gt=0)

    @field_validator("R_i", "R_o")
    @classmethod
    def _in_metres(cls, radius: float, info: ValidationInfo) -> float:
        key, R_i = info.field_name, info.data.get("R_i")
        if radius > MAX_RADIUS:
            raise _problem(
                f"{key} = {radius:.6g} m is larger than {MAX_RADIUS:g} m: is it in cm? "
                "expected metres"
            )
        if key == "R_o" and R_i is not None and radius <= R_i:
            raise _problem(
                f"R_o = {radius:.6g} m is not larger than R_i = {R_i:.6g} m: is one of them in "
                "cm? expected R_i < R_o in metres"
            )
        return radius


class _Stress(_Table):
    """``[stress]``: the confining pressure and the wall stresses, each with its se."""

    P: float = _number("Pa", gt=0)
    P_se: float = _number("Pa", gt=0)
    tau_i: float | None = _number("Pa", None, ge=0)
    tau_i_se: float | None = _number("Pa", None, gt=0)
    tau_o: float | None = _number("Pa", None, ge=0)
    tau_o_se: float | None = _number("Pa", None, gt=0)

    @model_validator(mode="wrap")
    @classmethod
    def _pairs_given_together(cls, stress: Any, handler: ValidatorFunctionWrapHandler) -> Self:
        model, errors = _run(handler, stress)
        given = stress if isinstance(stress, dict) else {}
        problems = {}
        for a, b in (("tau_i", "tau_i_se"), ("tau_o", "tau_o_se")):
            if (a in given) != (b in given):
                missing = b if a in given else a
                problems[missing] = (
                    f"missing key '{missing}' in [stress]: {a} and {b} must be given together"
                )
        return _result(model, errors, problems)


class _SlowRun(_Table):
    """``[slow_run]``: the static friction coefficient from a very slow run."""

    mu_s: float = _number(gt=0)
    mu_s_se: float = _number(gt=0)


class _Provenance(_Table):
    """``[provenance]``: how the data were made; ``[provenance.truth]`` is free-form."""

    synthetic: bool = False
    note: _Text | None = None
    truth: dict[str, Any] | None = None

    @field_validator("truth")
    @classmethod
    def _only_for_synthetic_data(cls, truth: dict, info: ValidationInfo) -> dict:
        if not info.data.get("synthetic"):
            raise _problem(
                "[provenance.truth] is only allowed for synthetic data; expected "
                "synthetic = true in [provenance]"
            )
        return truth


class _Tracking(_Table):
    """``[tracking]``, written by ``bayes-rheo profiles``: how the profile was made."""

    floor: float | None = _number("m/s", None, gt=0)
    positional_noise: float | None = _number("m", None, gt=0)
    frame_rate: float | None = _number("1/s", None, gt=0)
    frames: float | None = _number(default=None, gt=0)
    block_frames: float | None = _number(default=None, gt=0)
    ring_width: float | None = _number("m", None, gt=0)
    ring_start: float | None = _number("m", None)
    linked: bool | None = None
    source: _Text | None = None


class _Meta(_Table):
    """A meta.toml document.

    Validated with the context ``folder``, the dataset folder its name must match (None
    for one still to be written from the name, beside the context's ``file``).
    """

    dataset: _Text
    particle: _Text
    material: _Text
    d: float = _number("m", gt=0)
    rho: float = _number("kg/m^3", gt=0)
    shape: Annotated[dict[_ShapeName, _Fraction], WrapValidator(_sums_to_one)]
    cell: _Cell
    stress: _Stress
    slow_run: _SlowRun | None = None
    provenance: _Provenance | None = None
    tracking: _Tracking | None = None

    @field_validator("dataset")
    @classmethod
    def _names_its_folder(cls, name: str, info: ValidationInfo) -> str:
        folder = info.context["folder"] or info.context["file"].parent / name
        folder_name = folder.resolve().name
        if name != folder_name:
            raise _problem(
                f"dataset = {name!r} does not match the folder name {folder_name!r}; "
                "expected the folder to be data/<dataset>/"
            )
        return name

    @model_validator(mode="wrap")
    @classmethod
    def _grain_fits_the_gap(cls, document: Any, handler: ValidatorFunctionWrapHandler) -> Self:
        meta, errors = _run(handler, document)
        failed = {error["loc"] for error in errors}
        passed = _values(cls, document, failed) if isinstance(document, dict) else {}
        d, R_i, R_o = (passed.get(key) for key in ("d", "cell.R_i", "cell.R_o"))
        problems = {}
        # R_o passed, so it is larger than R_i (which passed too)
        if None not in (d, R_i, R_o) and d > (R_o - R_i) / 10:
            problems["d"] = (
                f"d = {d:.6g} m is larger than a tenth of the gap R_o - R_i = {R_o - R_i:.6g} m: "
                "is it in cm? expected metres"
            )
        return _result(meta, errors, problems)


# --------------------------------------------------------------------------- meta.toml messages

#: How pydantic's value errors read: ``{unit}`` is the key's unit with a leading space.
_WORDS = {
    "finite_number": "{key} = {value} is not a finite number",
    "greater_than": "{key} = {value:.6g}{unit} is not positive; expected {key} > 0",
    "greater_than_equal": "{key} = {value:.6g}{unit} is negative; expected {key} >= 0",
    "fraction": "{key} = {value:.6g}; expected a number fraction 0 <= {key} <= 1",
}
#: The kind of value each of pydantic's type errors expected.
_KINDS = {
    "float_type": "number",
    "string_type": "string",
    "bool_type": "boolean",
    "model_type": "table",
    "dict_type": "table",
}


def _table_of(spec: FieldInfo | None) -> type[_Table] | None:
    """Return the model of a key that holds a table with fixed keys, else None."""
    annotation = spec.annotation if spec else None
    types = (annotation, *get_args(annotation))
    return next((t for t in types if isinstance(t, type) and issubclass(t, _Table)), None)


def _lookup(loc: tuple[str, ...]) -> tuple[type[_Table] | None, FieldInfo | None]:
    """Return the model of the table holding the last key of ``loc``, and its field."""
    model: type[_Table] | None = _Meta
    for key in loc[:-1]:
        model = _table_of(model.model_fields.get(key)) if model else None
    return model, model.model_fields.get(loc[-1]) if model else None


def _found(value: Any) -> str:
    """Say what was found instead, e.g. ``string '0.0085'`` or ``boolean true``."""
    if isinstance(value, bool):
        return f"boolean {str(value).lower()}"
    if isinstance(value, int | float):
        return f"number {value!r}"
    if isinstance(value, str):
        return f"string {value!r}"
    return (
        "table" if isinstance(value, dict) else "array" if isinstance(value, list) else "date/time"
    )


def _problem_of(error: ErrorDetails, file: Path) -> Problem:
    """Return a pydantic error as a problem, at its dotted key and as the format words it."""
    loc = tuple(str(part) for part in error["loc"] if part != "[key]")  # a shape name
    location, key, table = ".".join(loc), loc[-1], ".".join(loc[:-1])
    where = f"[{table}]" if table else "the top level"
    model, spec = _lookup(loc)
    unit = (spec.json_schema_extra or {}).get("unit", "") if spec else ""
    kind, value = error["type"], error["input"]
    if kind == "missing" and (_table_of(spec) or get_origin(spec.annotation) is dict):
        message = f"missing required table [{location}]"
    elif kind == "missing" and table:
        message = f"missing required key '{key}' in {where}"
    elif kind == "missing":
        message = (
            f"missing required key '{key}' at the top level; expected it before the first "
            "[table] header"
        )
    elif kind == "extra_forbidden":
        what = f"table [{key}]" if not table and isinstance(value, dict) else f"key '{key}'"
        message = f"unknown {what} in {where}; expected one of {', '.join(model.model_fields)}"
    elif kind in _KINDS:
        message = f"expected a {_KINDS[kind]}{f' [{unit}]' if unit else ''}, got {_found(value)}"
    elif kind in _WORDS:
        message = _WORDS[kind].format(key=key, value=value, unit=f" {unit}" if unit else "")
    else:
        message = error["msg"]
    return Problem(file, location, message)


def _position(error: ErrorDetails) -> tuple[int, ...]:
    """Sort key of an error: each table's unknown keys first, then its keys as declared."""
    position, model = [], _Meta
    for key in error["loc"]:
        if model is None:
            break
        keys = list(model.model_fields)
        position.append(keys.index(key) if key in keys else -1)
        model = _table_of(model.model_fields.get(key))
    return tuple(position)


def _values(
    model: type[_Table], table: dict[str, Any], failed: set[tuple], prefix: tuple = ()
) -> dict[str, Any]:
    """Return the values of ``table`` no problem is about, by dotted key."""
    values: dict[str, Any] = {}
    for key, spec in model.model_fields.items():
        loc = (*prefix, key)
        if key not in table:
            continue
        if _table_of(spec) and isinstance(table[key], dict):
            values.update(_values(_table_of(spec), table[key], failed, loc))
        elif not any(bad[: len(loc)] == loc for bad in failed):
            values[".".join(loc)] = table[key]
    return values


def _check_document(
    document: dict[str, Any], file: Path, folder: Path | None
) -> tuple[dict[str, Any], list[Problem]]:
    """Check a parsed meta.toml; return the valid values by dotted key and the problems.

    ``folder`` is the folder the dataset name must match (None: none yet). Without
    problems the values are as validated (numbers as float), else as in ``document``.
    """
    try:
        meta = _Meta.model_validate(document, context={"folder": folder, "file": file})
    except ValidationError as error:
        errors = sorted(error.errors(), key=_position)
        problems = [_problem_of(e, file) for e in errors]
        return _values(_Meta, document, {e["loc"] for e in errors}), problems
    return _values(_Meta, meta.model_dump(exclude_unset=True), set()), []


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
    values, problems = _check_document(document, report.file, folder)
    report.problems.extend(problems)
    return values


def check_meta_document(document: dict[str, Any], file: Path) -> tuple[dict[str, Any], list]:
    """Check a parsed meta.toml document that lives in another file (a tracks cell file).

    The checks of ``meta.toml`` but the dataset-name-equals-folder rule, with every
    problem naming ``file``. Returns the valid values by dotted key and the problems.
    """
    # the folder check does not apply: the dataset folder is written from the name
    return _check_document(document, Path(file), None)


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

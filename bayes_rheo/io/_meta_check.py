"""Checking meta.toml: parse it, validate it by its schema, word each error as a problem.

Pydantic reports each problem of :class:`~bayes_rheo.io._meta_schema._Meta` as an error
type, a location and the value found; :func:`_problem_of` words it as the format does,
at its dotted key, and :func:`_position` orders the problems as the keys are declared.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any, get_origin

from pydantic import ValidationError
from pydantic.fields import FieldInfo
from pydantic_core import ErrorDetails

from bayes_rheo.io._meta_schema import _Meta, _Table, _table_of, _values
from bayes_rheo.io._problems import Problem, _Report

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

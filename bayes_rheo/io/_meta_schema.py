"""The schema of meta.toml: one pydantic model per table, its keys' units, ranges and rules.

:class:`_Meta` validates a parsed meta.toml document; :mod:`bayes_rheo.io._meta_check`
words its errors as problems. :func:`_table_of` and :func:`_values` walk the models'
tables, for the rules here and for the wording there.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Self, get_args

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

#: Largest plausible cell radius [m]; larger radii are most likely given in cm.
MAX_RADIUS = 5.0
#: Tolerance on the sum of the shape number fractions.
SHAPE_SUM_TOLERANCE = 1e-6

# One pydantic model per table; number keys declare their unit and range. Pydantic
# reports each problem as an error type, a location and the value found, and
# :func:`_problem_of` (:mod:`bayes_rheo.io._meta_check`) words it as the format does. The
# other rules raise their own message from a validator: a rule on one key, or relating a
# key to an earlier key of its table (R_o to R_i, truth to synthetic), sees the earlier
# key only if it passed.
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
        raise PydanticCustomError("fraction", "not a number fraction")  # see _meta_check._WORDS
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


# --------------------------------------------------------------------------- tables


def _table_of(spec: FieldInfo | None) -> type[_Table] | None:
    """Return the model of a key that holds a table with fixed keys, else None."""
    annotation = spec.annotation if spec else None
    types = (annotation, *get_args(annotation))
    return next((t for t in types if isinstance(t, type) and issubclass(t, _Table)), None)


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

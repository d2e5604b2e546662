"""TOML in and out: meta.toml text from a dictionary, and input files read with one message."""

from __future__ import annotations

import tomllib
from pathlib import Path


def read_toml(path: Path, error: type[Exception]) -> dict:
    """Parse a TOML input file; raise ``error("file: why")`` if it cannot be read or parsed."""
    try:
        return tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise error(f"{path}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None


def pydantic_problems(path: Path, exc, prefix: tuple = ()) -> list[str]:
    """One ``file: where: message`` line per error of a pydantic ``ValidationError``."""
    lines = []
    for err in exc.errors():
        msg = "unknown key (a typo?)" if err["type"] == "extra_forbidden" else err["msg"]
        where = ".".join(
            f"[{p}]" if isinstance(p, int) else str(p) for p in (*prefix, *err["loc"])
        ).replace(".[", "[")
        lines.append(f"{path}: {where or '(top level)'}: {msg.removeprefix('Value error, ')}")
    return lines


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, int | float):
        return repr(float(value))
    raise TypeError(f"cannot write {value!r} to TOML")


def to_toml(meta: dict) -> str:
    """Write a ``meta.toml`` dictionary (scalars and nested tables) as TOML text."""
    lines: list[str] = []

    def table(prefix: str, content: dict) -> None:
        scalars = {k: v for k, v in content.items() if not isinstance(v, dict)}
        if prefix:
            lines.append(f"\n[{prefix}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
        for k, v in content.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}" if prefix else k, v)

    table("", meta)
    return "\n".join(lines).lstrip("\n") + "\n"

"""meta.toml text from a dictionary (the dataset writers' one TOML writer)."""

from __future__ import annotations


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

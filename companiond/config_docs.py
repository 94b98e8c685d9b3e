"""Generates docs/config.md from the config models: `python -m companiond.config_docs > docs/config.md`."""

from __future__ import annotations

import types
import typing
from typing import Any

from pydantic import BaseModel
from pydantic.fields import FieldInfo

from companiond.config import Config

_BOUND_SYMBOLS = {"ge": ">=", "gt": ">", "le": "<=", "lt": "<"}


def _type_name(annotation: Any) -> str:
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return " \\| ".join(f"`{a!r}`".replace("'", '"') for a in typing.get_args(annotation))
    if origin is tuple:
        args = typing.get_args(annotation)
        return f"{len(args)} x {_type_name(args[0])}"
    if typing.get_origin(annotation) is typing.Annotated:
        return _type_name(typing.get_args(annotation)[0])
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(annotation) if a is not type(None)) + " (optional)"
    return getattr(annotation, "__name__", str(annotation))


def _bounds(info: FieldInfo) -> str:
    metadata = list(info.metadata)
    prefix = ""
    if typing.get_origin(info.annotation) is tuple:
        element = typing.get_args(info.annotation)[0]
        if typing.get_origin(element) is typing.Annotated:
            metadata = [m for arg in typing.get_args(element)[1:] for m in getattr(arg, "metadata", [arg])]
            prefix = "each "
    parts = []
    for meta in metadata:
        for attr, symbol in _BOUND_SYMBOLS.items():
            value = getattr(meta, attr, None)
            if value is not None:
                parts.append(f"{symbol} {value:g}" if isinstance(value, float) else f"{symbol} {value}")
    return prefix + ", ".join(parts) if parts else "-"


def _default(info: FieldInfo) -> str:
    if info.default is None:
        return "unset"
    value = info.get_default(call_default_factory=True)
    if isinstance(value, tuple):
        value = list(value)
    return f"`{value!r}`".replace("'", '"')


def _section(model: type[BaseModel], prefix: str, out: list[str]) -> None:
    rows = []
    children = []
    for name, info in model.model_fields.items():
        annotation = info.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            children.append((name, annotation))
            continue
        extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
        rows.append(f"| `{name}` | {_type_name(annotation)} | {_default(info)} | {extra.get('unit', '')} "
                    f"| {_bounds(info)} | {info.description or ''} |")
    if rows:
        out.append(f"## `[{prefix}]`\n")
        if model.__doc__ and model.__doc__ != BaseModel.__doc__:
            out.append(model.__doc__.strip() + "\n")
        out.append("| key | type | default | unit | bounds | description |")
        out.append("|---|---|---|---|---|---|")
        out.extend(rows)
        out.append("")
    for name, child in children:
        _section(child, f"{prefix}.{name}" if prefix else name, out)


def render() -> str:
    out = [
        "# Configuration reference",
        "",
        "Generated from `companiond/config.py` by `python -m companiond.config_docs`; do not edit by hand",
        "(a test fails when this file is stale). Every key is optional: a missing key takes the default",
        "shown, an unknown key or an out-of-range value stops the daemon with exit code 78.",
        "`companiond check-config PATH` validates a file and prints the effective configuration.",
        "Types are TOML's own: no string to number, integer to boolean or float to integer; an integer",
        "is accepted for a float key.",
        "",
    ]
    _section(Config, "", out)
    return "\n".join(out)


if __name__ == "__main__":
    print(render(), end="")

"""Declare each configuration parameter once: a frozen dataclass field with type, default, unit, rule, doc.

``build(cls, doc, path)`` reads one YAML mapping into ``cls``, checking types and rules, refusing unknown
keys (a misspelled key must not pass silently) and naming the YAML path and line of every problem.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from collections.abc import Callable, Mapping
from enum import Enum
from typing import Any

from amrbridge.yamldoc import YamlDoc

_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")

#: rule name → (check, description); a check returns True when the value is fine.
RULES: Mapping[str, tuple[Callable[[Any], bool], str]] = {
    "gt0": (lambda v: v > 0, "must be > 0"),
    "ge0": (lambda v: v >= 0, "must be >= 0"),
    "unit_interval": (lambda v: 0 <= v <= 1, "must be within [0, 1]"),
    "name": (lambda v: bool(_NAME.match(v)), "must be letters, digits, '_' or '-'"),
}


def spec(default: Any = dataclasses.MISSING, *, unit: str = "", doc: str = "", rule: str | None = None,
         factory: Callable[[], Any] | None = None) -> Any:
    """A dataclass field carrying its unit, description and validation rule."""
    meta = {"unit": unit, "doc": doc, "rule": rule}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _describe(v: Any) -> str:
    return f"{v!r}" if not isinstance(v, str) else f"'{v}'"


def convert(value: Any, hint: Any, doc: YamlDoc, path: str) -> Any:
    """Convert one YAML value to the annotated type, or raise ConfigError naming ``path``."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        return convert(value, args[0], doc, path)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise doc.error(path, f"expected a number, got {_describe(value)}")
        if not math.isfinite(value):
            raise doc.error(path, f"expected a finite number, got {value}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise doc.error(path, f"expected a whole number, got {_describe(value)}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise doc.error(path, f"expected true or false, got {_describe(value)}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise doc.error(path, f"expected a string, got {_describe(value)}")
        return value
    if isinstance(hint, type) and issubclass(hint, Enum):
        for member in hint:
            if value == member.value or (isinstance(value, str) and value.lower() == member.name.lower()):
                return member
        choices = " | ".join(str(m.value) for m in hint)
        raise doc.error(path, f"expected one of {choices}, got {_describe(value)}")
    if origin is tuple:
        if not isinstance(value, list):
            raise doc.error(path, f"expected a list, got {_describe(value)}")
        (item,) = typing.get_args(hint)[:1]
        return tuple(convert(v, item, doc, f"{path}[{i}]") for i, v in enumerate(value))
    if origin in (dict, Mapping) or hint is dict:
        if not isinstance(value, dict):
            raise doc.error(path, f"expected a mapping, got {_describe(value)}")
        return dict(value)
    if dataclasses.is_dataclass(hint):
        return build(hint, doc, path, value)
    raise TypeError(f"schema: unsupported type {hint!r} at {path}")  # a bug in a schema, not user input


def build(cls: type, doc: YamlDoc, path: str, mapping: Any) -> Any:
    """Build dataclass ``cls`` from ``mapping`` (the YAML value at ``path``; None = all defaults)."""
    if mapping is None:
        mapping = {}
    if not isinstance(mapping, dict):
        raise doc.error(path, f"expected a mapping, got {_describe(mapping)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(map(str, mapping)) - set(fields))
    if unknown:
        key = unknown[0]
        raise doc.error(f"{path}.{key}" if path else key,
                        f"unknown key '{key}' (expected one of: {', '.join(sorted(fields))})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        sub = f"{path}.{name}" if path else name
        if name not in mapping:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise doc.error(sub, "required")
            continue
        value = convert(mapping[name], hints[name], doc, sub)
        rule = f.metadata.get("rule")
        if rule and value is not None:
            check, text = RULES[rule]
            if not check(value):
                unit = f.metadata.get("unit") or ""
                raise doc.error(sub, f"{text}{(' ' + unit) if unit and rule != 'name' else ''}, got {value!r}")
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except ValueError as exc:  # cross-field checks in __post_init__
        raise doc.error(path, str(exc)) from None


def describe(cls: type, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(path, default, unit, doc) rows for documentation and ``--help`` output."""
    rows = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(hints[f.name]):
            rows.extend(describe(hints[f.name], f"{path}."))
            continue
        default = f.default if f.default is not dataclasses.MISSING else (
            "(required)" if f.default_factory is dataclasses.MISSING else f.default_factory())
        if isinstance(default, Enum):
            default = default.value
        rows.append((path, repr(default), f.metadata.get("unit", ""), f.metadata.get("doc", "")))
    return rows

"""Declare each configuration parameter once: a frozen dataclass field with type, default, unit, rule, doc.

Every section of the robot YAML is such a dataclass; one loader reads them all::

    @dataclass(frozen=True)
    class ControlSection(Checked):
        control_rate: float = spec(50.0, unit="Hz", doc="setpoint frames per second", rule=between(0.1, 2000))

- ``build(cls, mapping, path, doc)`` reads one YAML mapping into ``cls``: it converts every value to the
  annotated type, checks the field's rule, refuses unknown keys (a misspelled key must not pass silently)
  and names the YAML path and line of every problem (``robot.yaml:14: drive.wheels[2].gamma: …``).
- ``validate(obj)`` runs the same conversion checks and rules on an object built in code; a ``Checked``
  dataclass calls it from ``__post_init__``, so ``dataclasses.replace`` cannot make an invalid one either.
- ``describe(cls)`` lists (path, type, default, unit, rule, doc) for the generated reference
  (docs/configuration.md) and ``to_data(obj)`` turns an object back into the YAML shape.

Conventions the loader applies to every key:

- ``T | None`` fields: ``null`` (or leaving the key out, when the default is ``null``) means "off / no
  limit". NaN is never a value, and infinity is refused: "no limit" is written as ``null``.
- A field whose unit is ``rad`` (``rad/s``) also takes degrees written as ``90deg`` (``30deg/s``), converted
  here, at the edge.
- ``int`` fields take integral floats (``1e6``); ``Path`` fields are relative to the YAML file's folder.
- Cross-field rules live in the dataclass's ``__post_init__`` and raise :class:`Invalid` naming the key.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import re
import types
import typing
from collections.abc import Callable, Mapping
from enum import Enum
from pathlib import Path
from typing import Any, TypeGuard

from amrbridge.errors import ConfigError

if typing.TYPE_CHECKING:
    from amrbridge.yamldoc import YamlDoc


class Invalid(ConfigError):
    """A value is wrong. ``path`` is relative to the object being built; the loader anchors it in the file."""


# ---------------------------------------------------------------------------------------------- rules
@dataclasses.dataclass(frozen=True)
class Rule:
    """A validation rule: ``check(value)`` is True/None when fine, False (→ ``must be <text>``), a message,
    or (relative path, message) when the problem is inside the value (``[1]``, ``feedback``).

    ``lo``/``hi`` are the numeric bounds where the rule has them (documentation, property tests).
    """

    text: str
    check: Callable[[Any], bool | str | tuple[str, str] | None]
    lo: float | None = None
    hi: float | None = None
    each: bool = False  # apply to every item of a list

    def problem(self, value: Any) -> tuple[str | None, str] | None:
        verdict = self.check(value)
        if verdict is True or verdict is None:
            return None
        if isinstance(verdict, tuple):
            return verdict
        return None, f"must be {self.text}" if verdict is False else str(verdict)


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def gt(lo: float) -> Rule:
    return Rule(f"> {_num(lo)}", lambda v: v > lo, lo=lo)


def ge(lo: float) -> Rule:
    return Rule(f">= {_num(lo)}", lambda v: v >= lo, lo=lo)


def between(lo: float, hi: float) -> Rule:
    """lo ≤ v ≤ hi."""
    return Rule(f"within [{_num(lo)}, {_num(hi)}]", lambda v: lo <= v <= hi, lo=lo, hi=hi)


def above(lo: float, hi: float) -> Rule:
    """lo < v ≤ hi."""
    return Rule(f"within ({_num(lo)}, {_num(hi)}]", lambda v: lo < v <= hi, lo=lo, hi=hi)


def off_or_between(lo: float, hi: float) -> Rule:
    """0 (= off) or lo ≤ v ≤ hi."""
    return Rule(f"0 (off) or within [{_num(lo)}, {_num(hi)}]", lambda v: v == 0 or lo <= v <= hi, lo=0, hi=hi)


def angle(limit: float = 2 * math.pi, *, open_interval: bool = False) -> Rule:
    """|v| ≤ limit [rad] (< limit - 1e-6 when open), with a hint for degrees written without the suffix."""
    hi = limit - 1e-6 if open_interval else limit + 1e-12
    text = f"within ({-limit:.4g}, {limit:.4g})" if open_interval else f"within [{-limit:.4g}, {limit:.4g}]"

    def check(v: float) -> bool | str:
        if abs(v) <= hi:
            return True
        # a round number beyond a turn was most likely meant in degrees
        hint = f" (degrees? write {v:g}deg)" if abs(v) > 2 * math.pi and v == round(v, 2) else ""
        return f"must be {text} rad, got {v:g}{hint}"
    return Rule(text, check, lo=-hi if open_interval else -limit, hi=hi if open_interval else limit)


def one_of(*choices: str) -> Rule:
    return Rule(" | ".join(choices), lambda v: v in choices or f"expected one of {' | '.join(choices)}, got {v!r}")


def non_empty() -> Rule:
    return Rule("non-empty", lambda v: len(v) > 0 or "must not be empty")


def unique() -> Rule:
    def check(v: Any) -> bool | str:
        for i, item in enumerate(v):
            if item in v[:i]:
                return f"{item!r} is listed twice (items {list(v).index(item)} and {i})"
        return True
    return Rule("without repeats", check)


def each(rule: Rule) -> Rule:
    """``rule`` applied to every item of a list (errors name the item: ``listen[1]``)."""
    return dataclasses.replace(rule, each=True)


def keys_in(allowed: Mapping[str, Any] | tuple[str, ...], text: str = "keys listed below") -> Rule:
    def check(v: Mapping[str, Any]) -> bool | tuple[str, str]:
        for k in v:
            if k not in allowed:
                near = difflib.get_close_matches(str(k), allowed, n=1)
                hint = f"did you mean '{near[0]}'? " if near else ""
                return str(k), f"unknown key '{k}' ({hint}expected one of: {', '.join(allowed)})"
        return True
    return Rule(text, check)


_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
NAME = Rule("letters, digits, '_' or '-'", lambda v: bool(_NAME.match(v)))

#: The rule names of the first schema version (still accepted by ``spec(rule="gt0")``).
RULES: Mapping[str, Rule] = {"gt0": gt(0), "ge0": ge(0), "unit_interval": between(0, 1), "name": NAME}


# ---------------------------------------------------------------------------------------------- fields
def spec(default: Any = dataclasses.MISSING, *, unit: str = "", doc: str = "", rule: Rule | str | None = None,
         factory: Callable[[], Any] | None = None, key: bool = False, internal: bool = False,
         compare: bool = True, hash: bool | None = None, repr: bool = True) -> Any:  # noqa: A002
    """A dataclass field carrying its unit, description and validation rule.

    ``key``: the field is filled from the enclosing mapping's key (``protocol.wheels.<name>``);
    ``internal``: not a YAML key (derived by the loader).
    """
    meta = {"unit": unit, "doc": doc, "rule": RULES[rule] if isinstance(rule, str) else rule, "key": key,
            "internal": internal}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta, compare=compare, hash=hash, repr=repr)
    return dataclasses.field(default=default, metadata=meta, compare=compare, hash=hash, repr=repr)


class Checked:
    """Mixin: validate every field against its declaration when the dataclass is built."""

    __slots__ = ()

    def __post_init__(self) -> None:
        validate(self)


@functools.cache
def hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_section(hint: Any) -> TypeGuard[type]:
    """``hint`` is a dataclass type (a nested section)."""
    return isinstance(hint, type) and dataclasses.is_dataclass(hint)


def _fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.init]


def _yaml_fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in _fields(cls) if not f.metadata.get("internal") and not f.metadata.get("key")]


def _required(f: dataclasses.Field) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


# ---------------------------------------------------------------------------------------------- conversion
_ANGLE_UNITS: Mapping[str, Mapping[str, float]] = {
    "rad": {"rad": 1.0, "deg": math.pi / 180.0},
    "rad/s": {"rad/s": 1.0, "deg/s": math.pi / 180.0},
}
_QUANTITY = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(deg/s|rad/s|deg|rad)\s*$")


def _describe(v: Any) -> str:
    if v is None:
        return "null"
    return f"'{v}'" if isinstance(v, str) else repr(v)


def _join(path: str | None, sub: str | None) -> str | None:
    if not sub:
        return path
    if not path:
        return sub
    return f"{path}{sub}" if sub.startswith("[") else f"{path}.{sub}"


def _optional(hint: Any) -> tuple[Any, bool]:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return args[0], len(args) < len(typing.get_args(hint))
    return hint, False


def _float(value: Any, unit: str, optional: bool) -> float:
    if isinstance(value, str) and unit in _ANGLE_UNITS:
        m = _QUANTITY.match(value)
        if m is None or m.group(2) not in _ANGLE_UNITS[unit]:
            alt = " or ".join(f"'{u}'" for u in _ANGLE_UNITS[unit] if u != unit)
            raise Invalid(f"expected a number in {unit} or in {alt} (e.g. 90{'deg' if unit == 'rad' else 'deg/s'}), "
                          f"got {_describe(value)}")
        return float(m.group(1)) * _ANGLE_UNITS[unit][m.group(2)]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise Invalid(f"expected a number{f' [{unit}]' if unit else ''}, got {_describe(value)}")
    off = " (to switch it off, leave the key out or write null)" if optional else ""
    if math.isnan(value):
        raise Invalid(f"NaN is not a value{off}")
    if math.isinf(value):
        raise Invalid(f"expected a finite number, got {value}{off}")
    return float(value)


def convert(value: Any, hint: Any, meta: Mapping[str, Any] | None = None, base_dir: Path | None = None) -> Any:
    """Convert one YAML value to the annotated type. Raises :class:`Invalid` (path relative to the value)."""
    meta = meta or {}
    hint, optional = _optional(hint)
    if value is None:
        if optional:
            return None
        if _is_section(hint):
            return _build(hint, {}, None, base_dir)
    origin = typing.get_origin(hint)
    if hint is float:
        return _float(value, meta.get("unit", ""), optional)
    if hint is int:
        if isinstance(value, float) and math.isfinite(value) and value.is_integer():
            return int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise Invalid(f"expected a whole number, got {_describe(value)}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise Invalid(f"expected true or false, got {_describe(value)}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise Invalid(f"expected a string, got {_describe(value)}")
        return value
    if hint is Path:
        if isinstance(value, Path):
            return value
        if not isinstance(value, str) or not value:
            raise Invalid(f"expected a file path, got {_describe(value)}")
        p = Path(value).expanduser()
        return base_dir / p if base_dir is not None and not p.is_absolute() else p
    if isinstance(hint, type) and issubclass(hint, Enum):
        if isinstance(value, hint):
            return value
        for member in hint:
            if value == member.value or (isinstance(value, str) and value.lower() == member.name.lower()):
                return member
        raise Invalid(f"expected one of {' | '.join(str(m.value) for m in hint)}, got {_describe(value)}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise Invalid(f"expected a list, got {_describe(value)}")
        item = typing.get_args(hint)[0]
        out = []
        for i, v in enumerate(value):
            try:
                out.append(convert(v, item, None, base_dir))
            except Invalid as exc:
                raise Invalid(exc.reason, path=_join(f"[{i}]", exc.path)) from None
        return tuple(out)
    if origin in (dict, Mapping) or hint is dict:
        if not isinstance(value, Mapping):
            raise Invalid(f"expected a mapping, got {_describe(value)}")
        args = typing.get_args(hint)
        item = args[1] if len(args) == 2 else Any
        out_map: dict[str, Any] = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise Invalid(f"expected a name as key, got {_describe(k)}", path=str(k))
            try:
                if _is_section(item):
                    out_map[k] = v if isinstance(v, item) else _build(item, v, k, base_dir)
                else:
                    out_map[k] = convert(v, item, None, base_dir)
            except Invalid as exc:
                raise Invalid(exc.reason, path=_join(k, exc.path)) from None
        return out_map
    if _is_section(hint):
        return value if isinstance(value, hint) else _build(hint, value, None, base_dir)
    if hint is Any:
        return value
    raise TypeError(f"schema: unsupported type {hint!r}")  # a bug in a schema, not user input


def _check(f: dataclasses.Field, value: Any) -> None:
    """The field's rule on its converted value; raises Invalid relative to the field."""
    rule: Rule | None = f.metadata.get("rule")
    if rule is None or value is None:
        return
    items = list(enumerate(value)) if rule.each else [(None, value)]
    for i, v in items:
        problem = rule.problem(v)
        if problem is not None:
            sub, why = problem
            unit = f.metadata.get("unit") or ""
            if why.startswith("must be") and ", got" not in why:
                why = f"{why}{' ' + unit if unit and rule is not NAME else ''}, got {_describe(v)}"
            raise Invalid(why, path=_join(f"[{i}]" if i is not None else None, sub))


def _build(cls: type, mapping: Any, key: str | None, base_dir: Path | None) -> Any:
    if mapping is None:
        mapping = {}
    if not isinstance(mapping, Mapping):
        raise Invalid(f"expected a mapping, got {_describe(mapping)}")
    fields = {f.name: f for f in _yaml_fields(cls)}
    for k in mapping:
        if str(k) not in fields:
            near = difflib.get_close_matches(str(k), fields, n=1)
            hint = f"did you mean '{near[0]}'? " if near else ""
            raise Invalid(f"unknown key '{k}' ({hint}expected one of: {', '.join(fields)})", path=str(k))
    kwargs: dict[str, Any] = {}
    types_ = hints(cls)
    for f in _fields(cls):
        if f.metadata.get("key"):
            kwargs[f.name] = key
            continue
        if f.metadata.get("internal"):
            continue
        if f.name not in mapping:
            if _required(f):
                what = ", ".join(x for x in (f.metadata.get("unit"), f.metadata.get("doc")) if x)
                raise Invalid(f"required ({what})" if what else "required", path=f.name)
            continue
        try:
            value = convert(mapping[f.name], types_[f.name], f.metadata, base_dir)
            _check(f, value)
        except Invalid as exc:
            raise Invalid(exc.reason, path=_join(f.name, exc.path)) from None
        kwargs[f.name] = value
    try:
        return cls(**kwargs)
    except Invalid:
        raise
    except ConfigError as exc:  # a relative error from a nested object built in __post_init__
        raise Invalid(exc.reason, path=exc.path) from None
    except ValueError as exc:  # cross-field checks that do not name a key
        raise Invalid(str(exc)) from None


def build(cls: type, mapping: Any, path: str = "", doc: YamlDoc | None = None, *, key: str | None = None,
          base_dir: Path | None = None) -> Any:
    """Build dataclass ``cls`` from ``mapping`` (the YAML value at ``path``; None = all defaults).

    Raises:
        ConfigError: naming ``path`` + the key, with the file and line when ``doc`` is given.
    """
    if base_dir is None and doc is not None:
        base_dir = doc.base_dir
    try:
        return _build(cls, mapping, key, base_dir)
    except Invalid as exc:
        raise anchor(exc, path, doc) from None


def anchor(exc: ConfigError, path: str, doc: YamlDoc | None) -> ConfigError:
    """A relative error (from :func:`build` or a ``__post_init__``) placed at ``path`` in ``doc``."""
    full = _join(path, exc.path) or ""
    if doc is not None:
        return doc.error(full, exc.reason)
    return ConfigError(exc.reason, path=full or None)


def validate(obj: Any) -> None:
    """Check a dataclass built in code against its declarations. Raises Invalid naming the field."""
    cls: type = type(obj)
    types_ = hints(cls)
    for f in _fields(cls):
        if f.metadata.get("internal"):
            continue
        value = getattr(obj, f.name)
        try:
            _check(f, convert(value, types_[f.name], f.metadata))
        except Invalid as exc:
            raise Invalid(exc.reason, path=_join(f.name, exc.path)) from None


# ---------------------------------------------------------------------------------------------- back to data
def to_data(obj: Any) -> Any:
    """A built object back in the YAML shape (what ``build`` reads): the effective configuration."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_data(getattr(obj, f.name)) for f in _yaml_fields(type(obj))}
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, Mapping):
        return {str(k): to_data(v) for k, v in obj.items()}
    if isinstance(obj, tuple | list):
        return [to_data(v) for v in obj]
    return obj


# ---------------------------------------------------------------------------------------------- documentation
@dataclasses.dataclass(frozen=True)
class Row:
    """One documented key."""

    path: str
    type: str
    default: str
    unit: str
    rule: str
    doc: str
    hint: Any = dataclasses.field(repr=False, compare=False, default=None)
    field: dataclasses.Field | None = dataclasses.field(repr=False, compare=False, default=None)


def type_name(hint: Any) -> str:
    hint, optional = _optional(hint)
    origin = typing.get_origin(hint)
    if hint is float:
        name = "number"
    elif hint is int:
        name = "integer"
    elif hint is bool:
        name = "bool"
    elif hint is str:
        name = "string"
    elif hint is Path:
        name = "file"
    elif isinstance(hint, type) and issubclass(hint, Enum):
        name = " \\| ".join(str(m.value) for m in hint)
    elif origin is tuple:
        name = f"list of {type_name(typing.get_args(hint)[0])}"
    elif origin in (dict, Mapping) or hint is dict or dataclasses.is_dataclass(hint):
        name = "mapping"
    else:
        name = str(hint)
    return f"{name} or null" if optional else name


def default_text(f: dataclasses.Field) -> str:
    if _required(f):
        return "required"
    factory = f.default_factory  # not required: a default or a factory
    value = factory() if f.default is dataclasses.MISSING and factory is not dataclasses.MISSING else f.default
    data = to_data(value)
    if data is None:
        return "null"
    if isinstance(data, bool):
        return "true" if data else "false"
    if isinstance(data, float) and data.is_integer() and abs(data) < 1e15:
        return repr(data)
    if isinstance(data, list):
        return "[" + ", ".join(map(str, data)) + "]"
    return str(data) if not isinstance(data, dict) else ("{}" if not data else str(data))


def describe(cls: type, prefix: str = "") -> list[Row]:
    """Every key of ``cls`` and its nested sections, depth first, as documentation rows."""
    rows: list[Row] = []
    types_ = hints(cls)
    for f in _yaml_fields(cls):
        path = f"{prefix}{f.name}"
        hint = types_[f.name]
        inner, _ = _optional(hint)
        item = typing.get_args(inner)[0] if typing.get_origin(inner) is tuple else None
        value = typing.get_args(inner)[1] if typing.get_origin(inner) in (dict, Mapping) and \
            len(typing.get_args(inner)) == 2 else None
        if _is_section(inner):
            rows.extend(describe(inner, f"{path}."))
            continue
        rule: Rule | None = f.metadata.get("rule")
        rows.append(Row(path, type_name(hint), default_text(f), f.metadata.get("unit", ""),
                        rule.text if rule is not None else "", f.metadata.get("doc", ""), hint, f))
        if _is_section(item):
            rows.extend(describe(item, f"{path}[i]."))
        elif _is_section(value):
            rows.extend(describe(value, f"{path}.<name>."))
    return rows

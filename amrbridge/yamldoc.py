"""YAML loading that remembers where every value came from, so errors can name the file, line and path.

The dialect is PyYAML's safe loader with three changes, each refused or fixed at the edge:

- **no anchors, aliases or merge keys** (``&a``, ``*a``, ``<<``): a robot file has no use for them, and an
  alias bomb would expand exponentially; refused with the line of the first one;
- **duplicate keys are errors** naming both lines (YAML says keys are unique; PyYAML lets the last win);
- **numbers as YAML 1.2 reads them**: ``1e9``, ``1.0e9``, ``-2.5E-3``, ``.5`` are floats (YAML 1.1 needs a
  dot and a signed exponent, so it reads ``1e9`` as a string).

Values set from the command line (``--set PATH=VALUE``, ``sim --slip-wheel W``) are parsed by the same
loader and recorded with the flag that set them: errors about them read ``--flag: path: message``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import yaml

from amrbridge.errors import ConfigError

#: A robot file is a few kB; anything this large is not one (and would only cost memory to parse).
MAX_BYTES = 1 << 20

_FLOAT = re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*\.[0-9_]*|\.[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)?
                        |[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+
                        |[-+]?\.(?:inf|Inf|INF)
                        |\.(?:nan|NaN|NAN))$""", re.X)


_INT = re.compile(r"^[-+]?(?:[0-9][0-9_]*|0x[0-9a-fA-F_]+|0o[0-7_]+|0b[01_]+)$")


class _Loader(yaml.SafeLoader):
    """SafeLoader without anchors/aliases, with YAML 1.2 numbers."""

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            # the pure-Python SafeLoader's marks are yaml.error.Mark (the stubs also allow libyaml's)
            raise yaml.composer.ComposerError(None, None, f"aliases are not allowed (*{event.anchor})",
                                              cast("yaml.error.Mark | None", event.start_mark))
        if getattr(event, "anchor", None) is not None:
            raise yaml.composer.ComposerError(None, None, f"anchors are not allowed (&{event.anchor})",
                                              event.start_mark)
        return super().compose_node(parent, index)


def _construct_int(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> int:
    """YAML 1.2 integers: decimal (``017`` is 17, not YAML 1.1's octal 15), ``0x``, ``0o``, ``0b``."""
    text = str(loader.construct_scalar(node)).replace("_", "")
    sign = -1 if text.startswith("-") else 1
    digits = text.lstrip("+-")
    base = {"0x": 16, "0o": 8, "0b": 2}.get(digits[:2].lower(), 10)
    return sign * int(digits[2:] if base != 10 else digits, base)


_NUMBER_TAGS = ("tag:yaml.org,2002:float", "tag:yaml.org,2002:int")
_Loader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag not in _NUMBER_TAGS]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_Loader.add_implicit_resolver("tag:yaml.org,2002:int", _INT, list("-+0123456789"))
_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT, list("-+0123456789."))
_Loader.add_constructor("tag:yaml.org,2002:int", _construct_int)


@dataclass(frozen=True)
class YamlDoc:
    """A parsed YAML document plus the line (1-based) of each value, keyed by dotted path.

    ``origins`` maps a path set from the command line to the flag that set it (``--set``, ``--slip-wheel``).
    """

    data: Any
    source: str
    lines: dict[str, int] = field(default_factory=dict)
    origins: dict[str, str] = field(default_factory=dict)

    def error(self, path: str, message: str) -> ConfigError:
        """A ConfigError for ``path``: the flag that set it, else the nearest known line (its own or a parent's)."""
        p = path
        while p:
            if p in self.origins:
                return ConfigError(message, path=path or None, source=self.origins[p])
            p = parent(p)
        p = path
        while p and p not in self.lines:
            p = parent(p)
        line = self.lines.get(p) if p else None  # a key the file does not have: no line to point at
        return ConfigError(message, path=path or None, line=line, source=self.source)

    @property
    def base_dir(self) -> Path | None:
        """Folder that relative paths in the document are relative to (None for text without a file)."""
        return None if self.source.startswith("<") else Path(self.source).parent

    def override(self, flag: str, path: str, text: str | Any) -> None:
        """Set ``path`` (``a.b[2].c``) to ``text`` parsed as one YAML value, remembering ``flag`` for errors.

        Non-string values (``True`` from a switch) are used as they are. Raises ConfigError naming the flag.
        """
        value = parse_value(text, flag) if isinstance(text, str) else text
        parts = split_path(path, flag)
        node = self.data
        walked = ""
        for part, nxt in zip(parts, [*parts[1:], None], strict=True):
            here = _join(walked, part)
            if nxt is None:
                _assign(node, part, value, here, flag)
            else:
                child = _get(node, part)
                if child is None:
                    if isinstance(nxt, int):
                        raise ConfigError(f"not a list, so it has no item [{nxt}]", path=here, source=flag)
                    child = {}
                    _assign(node, part, child, here, flag)
                node = child
            walked = here
        self.origins[walked] = flag


def parent(path: str) -> str:
    """``a.b[2]`` → ``a.b``; ``a.b`` → ``a``."""
    if path.endswith("]"):
        return path[: path.rindex("[")]
    return path.rpartition(".")[0]


def _join(path: str, part: str | int) -> str:
    if isinstance(part, int):
        return f"{path}[{part}]"
    return f"{path}.{part}" if path else part


_PATH = re.compile(r"[A-Za-z0-9_\-]+(?:\[\d+\])*(?:\.[A-Za-z0-9_\-]+(?:\[\d+\])*)*")
_PART = re.compile(r"([A-Za-z0-9_\-]+)|\[(\d+)\]")


def split_path(path: str, flag: str) -> list[str | int]:
    """``drive.wheels[1].radius`` → ``['drive', 'wheels', 1, 'radius']``. Raises ConfigError naming ``flag``."""
    if not _PATH.fullmatch(path):
        raise ConfigError(f"expected a key path like 'limits.linear.x.max_velocity', got {path!r}", source=flag)
    return [m.group(1) if m.group(1) is not None else int(m.group(2)) for m in _PART.finditer(path)]


def _get(node: Any, part: str | int) -> Any:
    if isinstance(part, int):
        return node[part] if isinstance(node, list) and part < len(node) else None
    return node.get(part) if isinstance(node, dict) else None


def _assign(node: Any, part: str | int, value: Any, here: str, flag: str) -> None:
    if isinstance(part, int):
        if not isinstance(node, list):
            raise ConfigError(f"not a list, so it has no item [{part}]", path=parent(here), source=flag)
        if part >= len(node):
            raise ConfigError(f"no item [{part}] (the list has {len(node)})", path=here, source=flag)
        node[part] = value
    elif isinstance(node, dict):
        node[part] = value
    else:
        raise ConfigError(f"cannot set a key inside {node!r}", path=here, source=flag)


def _compose(text: str, source: str) -> yaml.Node | None:
    loader = _Loader(text)
    try:
        return loader.get_single_node()
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"invalid YAML: {problem}", line=line, source=source) from None
    except RecursionError:
        raise ConfigError("invalid YAML: nested too deeply", source=source) from None
    finally:
        loader.dispose()


def _construct(node: yaml.Node, source: str) -> Any:
    loader = _Loader("")
    try:
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise ConfigError(f"invalid YAML: {getattr(exc, 'problem', None) or exc}",
                          line=mark.line + 1 if mark is not None else None, source=source) from None
    finally:
        loader.dispose()


def _key(node: yaml.Node, source: str) -> str:
    if not isinstance(node, yaml.ScalarNode):
        raise ConfigError("invalid YAML: a key must be a plain value, not a list or mapping",
                          line=node.start_mark.line + 1, source=source)
    if node.tag == "tag:yaml.org,2002:merge":
        raise ConfigError("invalid YAML: merge keys (<<) are not allowed", line=node.start_mark.line + 1,
                          source=source)
    return str(_construct(node, source))


def _walk(node: yaml.Node, path: str, lines: dict[str, int], source: str) -> None:
    """Record the line of every path; refuse duplicate keys naming both lines."""
    lines[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        seen: dict[str, int] = {}
        for key, value in node.value:
            k = _key(key, source)
            child = f"{path}.{k}" if path else k
            line = key.start_mark.line + 1
            if k in seen:
                raise ConfigError(f"duplicate key '{k}' (first at line {seen[k]}, again at line {line})",
                                  path=child, line=line, source=source)
            seen[k] = line
            _walk(value, child, lines, source)
            lines[child] = line
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _walk(item, f"{path}[{i}]", lines, source)


def _load(text: str, source: str) -> tuple[Any, dict[str, int]]:
    if len(text) > MAX_BYTES:
        raise ConfigError(f"larger than {MAX_BYTES // 1024} KiB: not a robot configuration", source=source)
    node = _compose(text, source)
    if node is None:
        return None, {}
    lines: dict[str, int] = {}
    try:
        _walk(node, "", lines, source)
    except RecursionError:
        raise ConfigError("invalid YAML: nested too deeply", source=source) from None
    return _construct(node, source), lines


def parse_yaml(text: str, source: str = "<string>") -> YamlDoc:
    """Parse YAML text safely (no Python tags, no aliases, no duplicate keys), recording line numbers.

    Raises:
        ConfigError: the text is not valid YAML (with the line of the problem) or not a mapping.
    """
    data, lines = _load(text, source)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"expected a mapping at the top level, got {type(data).__name__}", source=source)
    return YamlDoc(data=data, source=source, lines=lines)


def parse_value(text: str, flag: str) -> Any:
    """One YAML value from the command line (``0.5``, ``90deg``, ``[tcp/127.0.0.1:7447]``, ``null``)."""
    try:
        return _load(text, flag)[0]
    except ConfigError as exc:  # a line number of a one-line flag value says nothing
        raise ConfigError(exc.reason, source=flag) from None


def load_yaml(path: str | Path) -> YamlDoc:
    """Read and parse a YAML file. Raises ConfigError if it cannot be read or parsed."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            raw = f.read(MAX_BYTES + 1)
        text = raw.decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config file: {exc.strerror or exc}", source=str(p)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file is not UTF-8: {exc}", source=str(p)) from None
    return parse_yaml(text, source=str(p))

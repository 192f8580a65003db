"""YAML loading that remembers where every value came from, so errors can name the file, line and path."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from amrbridge.errors import ConfigError


@dataclass(frozen=True)
class YamlDoc:
    """A parsed YAML document plus the line (1-based) of each value, keyed by dotted path."""

    data: Any
    source: str
    lines: dict[str, int] = field(default_factory=dict)

    def error(self, path: str, message: str) -> ConfigError:
        """A ConfigError for ``path`` with the nearest known line (the path's, or its parent's)."""
        p = path
        while p and p not in self.lines:
            p = _parent(p)
        return ConfigError(message, path=path or None, line=self.lines.get(p), source=self.source)


def _parent(path: str) -> str:
    if path.endswith("]"):
        return path[: path.rindex("[")]
    return path.rpartition(".")[0]


def _walk(node: yaml.Node, path: str, lines: dict[str, int]) -> None:
    lines[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        for key, value in node.value:
            k = key.value if isinstance(key, yaml.ScalarNode) else str(key)
            child = f"{path}.{k}" if path else str(k)
            lines[child] = key.start_mark.line + 1
            _walk(value, child, lines)
            lines[child] = key.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _walk(item, f"{path}[{i}]", lines)


def parse_yaml(text: str, source: str = "<string>") -> YamlDoc:
    """Parse YAML text safely (no Python tags), recording line numbers.

    Raises:
        ConfigError: the text is not valid YAML (with the line of the problem) or not a mapping.
    """
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"invalid YAML: {problem}", line=line, source=source) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"expected a mapping at the top level, got {type(data).__name__}", source=source)
    lines: dict[str, int] = {}
    if node is not None:
        _walk(node, "", lines)
    return YamlDoc(data=data, source=source, lines=lines)


def load_yaml(path: str | Path) -> YamlDoc:
    """Read and parse a YAML file. Raises ConfigError if it cannot be read or parsed."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config file: {exc.strerror or exc}", source=str(p)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file is not UTF-8: {exc}", source=str(p)) from None
    return parse_yaml(text, source=str(p))

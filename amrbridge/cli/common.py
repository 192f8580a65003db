"""Small helpers shared by the subcommands: config loading and number parsing at the edge."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from typing import Any

from amrbridge.config import Config, Override, load_config
from amrbridge.errors import ConfigError


def add_config_argument(p: argparse.ArgumentParser, *, suppress: bool = False) -> None:
    """``-c/--config`` and ``--set``; *suppress*: on a nested subcommand, so that the option works after it as
    well without its default overwriting what was given before it."""
    p.add_argument("--config", "-c", metavar="FILE", default=argparse.SUPPRESS if suppress else None,
                   help="robot YAML (default: the embedded differential-drive robot)")
    p.add_argument("--set", metavar="PATH=VALUE", action="append", dest="set_values",
                   default=argparse.SUPPRESS if suppress else [],
                   help="override one config key, e.g. --set limits.linear.x.max_velocity=0.5 (VALUE is YAML: "
                        "0.5, 90deg, null, [a, b]); repeatable; checked like the file")


def set_overrides(values: Sequence[str]) -> list[Override]:
    """``--set PATH=VALUE`` arguments as loader overrides (the value is parsed as YAML by the loader)."""
    out: list[Override] = []
    for item in values:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"expected PATH=VALUE, e.g. control.status_rate=5, got {item!r}", source="--set")
        out.append(("--set", key.strip(), value))
    return out


def config_of(args: argparse.Namespace, overrides: Sequence[Override] = ()) -> Config:
    """The robot config of a command: ``--config`` (or the embedded default), ``--set`` values, then the
    command's own flags that stand for config keys (``overrides``), all through the one loader."""
    return load_config(args.config, [*set_overrides(getattr(args, "set_values", ())), *overrides])


def finite_float(text: str) -> float:
    """argparse type: a finite float (NaN and inf are refused at the edge)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
    return v


def positive_float(text: str) -> float:
    v = finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0: {text!r}")
    return v


def float_list(text: str) -> list[float]:
    """argparse type: comma-separated finite floats, e.g. ``1.0,2,-0.5``."""
    parts = [t.strip() for t in text.split(",")]
    if not text.strip() or any(not t for t in parts):
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}")
    return [finite_float(t) for t in parts]


def print_json(obj: Any) -> None:
    json.dump(obj, sys.stdout, allow_nan=False)
    sys.stdout.write("\n")
    sys.stdout.flush()

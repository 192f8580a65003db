"""Small helpers shared by the subcommands: config loading and number parsing at the edge."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from amrbridge.config import Config, load_config


def add_config_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", metavar="FILE", default=None,
                   help="robot YAML (default: the embedded differential-drive robot)")


def config_of(args: argparse.Namespace) -> Config:
    return load_config(args.config)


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

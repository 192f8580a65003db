"""Layering, enforced: importing a core module loads no shell library.

The core (DESIGN.md "Layers") is pure: no I/O, no asyncio, no clocks. Each module matched by ``CORE`` is
imported alone in a fresh interpreter, with an import spy that records, for every forbidden top-level
package, the chain of modules whose import pulled it in. What counts:

- ``zenoh``, ``can`` (python-can), ``canopen`` and ``asyncio`` must not be imported at all. asyncio is
  checked as a whole rather than "no server was created": nothing in the stdlib, numpy or PyYAML that the
  core uses imports it, so its presence always means a chain from a core module into the shell.
- ``cantools`` only in the protocol compiler (``CANTOOLS_OK``), the one module that turns a DBC into codecs.
  cantools itself imports python-can (and python-can asyncio) at import time, so for the compiler those
  count as cantools' own when the recorded chain runs through cantools.
- no thread is started by an import.

A package's ``__init__`` runs before any of its modules, so an eager re-export of the compiler there puts
cantools into every sibling module; a lazy ``__getattr__`` (as ``amrbridge/__init__.py`` does) avoids it.

Private names stay in their package: ruff's SLF001 catches ``obj._name``, but no ruff rule sees a first-party
``from amrbridge.x import _name``; ``test_no_module_imports_another_packages_private_names`` does.

New files under the globs are covered automatically. ``KNOWN`` lists today's violations (being removed by
the issue-9 refactor) as strict xfails: when a module is fixed its entry must go.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from fnmatch import fnmatch
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: The core, as globs relative to the repository root (old and new layouts of the issue-9 refactor both).
CORE = (
    "amrbridge/errors.py",
    "amrbridge/kinematics/**/*.py",
    "amrbridge/odometry.py",
    "amrbridge/odometry_covariance.py",
    "amrbridge/odometry/**/*.py",
    "amrbridge/estimator.py",
    "amrbridge/feedback/**/*.py",
    "amrbridge/safety/**/*.py",
    "amrbridge/can/protocol.py",
    "amrbridge/can/protocol/**/*.py",
    "amrbridge/can/fastdecode.py",
    "amrbridge/can/fastencode.py",
    "amrbridge/messages.py",
    "amrbridge/schema.py",
    "amrbridge/config/schema.py",
    "amrbridge/service/core.py",
    "amrbridge/service/command_path.py",
    "amrbridge/service/status.py",
    "amrbridge/calibration/**/*.py",
    "amrbridge/can/cia402/state402.py",
    "amrbridge/can/cia402/units.py",
    "amrbridge/can/cia402/bus_errors.py",
    "amrbridge/service/core/**/*.py",
)

#: The DBC → codec compiler: the only core modules that may import cantools.
CANTOOLS_OK = ("amrbridge/can/protocol.py", "amrbridge/can/protocol/compile*.py")

FORBIDDEN = ("zenoh", "can", "canopen", "asyncio", "cantools")

#: module → why it fails today. Strict: an entry for a module that passes fails, and must be removed.
KNOWN: dict[str, str] = {}

# Runs in the fresh interpreter: argv[1] the module, argv[2] the forbidden top-level names (JSON).
_PROBE = r"""
import importlib, json, sys, threading

forbidden = set(json.loads(sys.argv[2]))
chains = {}

class Spy:
    def find_spec(self, name, path=None, target=None):
        if name in forbidden and name not in chains:
            chain, f = [], sys._getframe(1)
            while f is not None:
                if f.f_code.co_name == "<module>":
                    chain.append(f.f_globals.get("__name__", "?"))
                f = f.f_back
            chains[name] = [m for m in reversed(chain) if m != "__main__"] + [name]
        return None

sys.meta_path.insert(0, Spy())
threads = threading.active_count()
importlib.import_module(sys.argv[1])
print(json.dumps({"chains": chains, "threads": threading.active_count() - threads}))
"""


def core_files() -> list[str]:
    found = {p.relative_to(ROOT).as_posix() for g in CORE for p in ROOT.glob(g) if p.is_file()}
    return sorted(f for f in found if "__pycache__" not in f)


def module_name(rel: str) -> str:
    parts = rel.removesuffix(".py").split("/")
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def violations(rel: str, chains: dict[str, list[str]]) -> list[str]:
    compiler = any(fnmatch(rel, g) for g in CANTOOLS_OK)
    bad = []
    for name, chain in sorted(chains.items()):
        if compiler and (name == "cantools" or "cantools" in chain[:-1]):
            continue
        bad.append(f"{name}: " + " → ".join(chain))
    return bad


def _params() -> list:
    out = []
    for rel in core_files():
        mod = module_name(rel)
        marks = [pytest.mark.xfail(reason=KNOWN[mod], strict=True)] if mod in KNOWN else []
        out.append(pytest.param(rel, id=mod, marks=marks))
    return out


@pytest.mark.parametrize("rel", _params())
def test_core_module_imports_no_shell_library(rel):
    mod = module_name(rel)
    res = subprocess.run([sys.executable, "-c", _PROBE, mod, json.dumps(FORBIDDEN)], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, f"importing {mod} failed:\n{res.stderr}"
    report = json.loads(res.stdout.strip().splitlines()[-1])
    bad = violations(rel, report["chains"])
    assert not bad, f"{mod} is core but its import loads:\n  " + "\n  ".join(bad)
    assert report["threads"] == 0, f"importing {mod} started {report['threads']} thread(s)"


def test_the_globs_cover_the_core_and_known_entries_exist():
    mods = {module_name(rel) for rel in core_files()}
    # the modules the design names as core, as they are today (a rename must update CORE, not drop them)
    assert {"amrbridge.kinematics.model", "amrbridge.odometry", "amrbridge.safety.gate",
            "amrbridge.messages"} <= mods
    assert any(m.startswith("amrbridge.can.protocol") for m in mods)
    assert set(KNOWN) <= mods, f"KNOWN names modules that no longer exist: {sorted(set(KNOWN) - mods)}"


def test_the_spy_sees_a_violation():
    """The probe itself: a shell module is reported with the chain that loads Zenoh."""
    shell = "amrbridge.transport.zenoh_config"
    res = subprocess.run([sys.executable, "-c", _PROBE, shell, json.dumps(FORBIDDEN)], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    chains = json.loads(res.stdout.strip().splitlines()[-1])["chains"]
    assert chains["zenoh"] == [shell, "zenoh"]
    assert violations("amrbridge/transport/zenoh_config.py", chains)
    # the compiler may load cantools (and what cantools loads), nothing else
    assert violations("amrbridge/can/protocol.py", {"cantools": ["amrbridge.can.protocol", "cantools"],
                                                    "can": ["amrbridge.can.protocol", "cantools", "can"]}) == []
    assert violations("amrbridge/can/protocol.py", {"zenoh": ["amrbridge.can.protocol", "zenoh"]})


#: file → the private names it imports from another package today (issue-9 refactor). Exact: a new one fails,
#: and so does an entry that is no longer true.
KNOWN_PRIVATE_IMPORTS: dict[str, set[str]] = {}

def private_imports(path: Path) -> set[str]:
    """``from pkg.mod import _name`` in ``path`` where ``pkg`` is not the package ``path`` belongs to."""
    rel = path.relative_to(ROOT).with_suffix("")
    own = ".".join(rel.parts[:-1])
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # a package's own __init__ re-exporting its modules' private names is that package's business
            home = node.module if (ROOT / node.module.replace(".", "/") / "__init__.py").is_file() \
                else node.module.rpartition(".")[0]
            for alias in node.names:
                if alias.name.startswith("_") and not alias.name.startswith("__") and home != own:
                    out.add(f"{node.module}.{alias.name}")
    return out


def test_no_module_imports_another_packages_private_names():
    found = {}
    for path in sorted([*ROOT.glob("amrbridge/**/*.py"), *ROOT.glob("benchmarks/**/*.py")]):
        if names := private_imports(path):
            found[path.relative_to(ROOT).as_posix()] = names
    assert found == KNOWN_PRIVATE_IMPORTS


def test_the_private_import_check_sees_one(tmp_path, monkeypatch):
    pkg = tmp_path / "amrbridge" / "sub"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from amrbridge.sub.b import _mine\nfrom amrbridge.other import _theirs, public\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert private_imports(pkg / "a.py") == {"amrbridge.other._theirs"}

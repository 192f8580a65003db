"""pytest plugin used inside the test VM (``-p vm_collect_filter``; see run_vcan_tests.py).

Python under TCG emulation is ~10x slower than on the host, and collecting the whole suite
means importing every test module.  The host already collected ``-m vcan`` (fast) and
passes the test files that hold vcan tests in AMRBRIDGE_VM_COLLECT_FILES (os.pathsep
separated absolute paths).  Every other test module, and every folder that holds none of
them, is ignored here, so the selection is the same as a plain ``pytest -m vcan`` but only
the relevant modules are imported.  (Disable with AMRBRIDGE_VM_FULL_COLLECT=1.)
"""

from __future__ import annotations

import os
from pathlib import Path

_ALLOWED = {Path(p) for p in os.environ.get("AMRBRIDGE_VM_COLLECT_FILES", "").split(os.pathsep) if p}
_ANCESTORS = {parent for p in _ALLOWED for parent in p.parents}


def pytest_ignore_collect(collection_path: Path, config) -> bool | None:
    if not _ALLOWED:
        return None
    path = collection_path.absolute()
    if path in _ALLOWED or path in _ANCESTORS:
        return None
    if path.is_dir():
        return True  # holds no vcan test file: do not even load its conftest.py
    if path.suffix == ".py" and path.name != "conftest.py":
        return True
    return None

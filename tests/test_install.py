"""A non-editable install works: shipped resources, and the CLI run from a wheel in a fresh venv.

The ``install`` tests copy the source tree to a temporary folder (the build writes ``build/`` there, not in
the checkout), build the wheel with ``pip wheel --no-deps`` (setuptools from PyPI or the pip cache), install
it into a fresh virtual environment with its dependencies, and run ``amrbridge frames`` for every profile and
a 3 s ``amrbridge run`` of the embedded default from there, in a folder with no source tree around. They
run in ``make test`` (the host suite); about 20 s with a warm pip cache.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from amrbridge import resources
from amrbridge.can.mapping import ProtocolSection, protocol_spec
from amrbridge.can.profiles import PROFILES, ProtocolSpec, WheelLink, dbc_path
from amrbridge.can.protocol import compile_protocol
from amrbridge.config import load_config
from amrbridge.errors import ConfigError
from tests.helpers import ROOT, free_port, wait_until

PACKAGE_DBC_DIR = ROOT / "amrbridge" / "data" / "dbc"

# ---- resource lookup (in this environment) -----------------------------------------------------------------


def test_every_profile_ships_its_dbc_and_nothing_else():
    named = {p.dbc_file for p in PROFILES.values() if p.dbc_file is not None}
    assert set(resources.shipped_dbcs()) == named
    for name in named:
        path = resources.dbc_file(name)
        assert path.is_file() and path.resolve() == (PACKAGE_DBC_DIR / name).resolve()


@pytest.mark.parametrize("profile", ["amr_drive", "odrive", "vesc"])
def test_a_profile_resolves_to_its_shipped_file(profile):
    spec = ProtocolSpec(profile, None, (WheelLink("w", node_id=1),))
    assert dbc_path(spec) == resources.dbc_file(PROFILES[profile].dbc_file)


def test_a_shipped_name_resolves_and_a_wrong_one_names_the_shipped():
    assert resources.resolve_dbc("amrbridge:vesc.dbc") == resources.dbc_file("vesc.dbc")
    assert resources.resolve_dbc("robot/my.dbc") == Path("robot/my.dbc")
    for wrong in ("amrbridge:nope.dbc", "amrbridge:../data/default.yaml", "amrbridge:dbc/vesc.dbc"):
        with pytest.raises(ConfigError) as e:
            resources.resolve_dbc(wrong)
        assert e.value.path == "protocol.dbc" and "amr_drive.dbc, odrive_cansimple.dbc, vesc.dbc" in str(e.value)


def test_the_yaml_loader_keeps_a_shipped_name_and_anchors_a_path(tmp_path):
    model = load_config(None).drive.model
    shipped = protocol_spec(ProtocolSection(dbc="amrbridge:amr_drive.dbc"), model, tmp_path)
    assert shipped.dbc == "amrbridge:amr_drive.dbc"
    own = protocol_spec(ProtocolSection(dbc="my.dbc"), model, tmp_path)
    assert own.dbc == str(tmp_path / "my.dbc")
    # the shipped file named explicitly is the profile's own file, and compiles
    assert dbc_path(shipped) == dbc_path(dataclasses.replace(shipped, dbc=None))
    compile_protocol(shipped)


# ---- the wheel in a fresh venv -----------------------------------------------------------------------------

_NOT_SOURCE = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", ".cache",
                                     "out", ".pytest_cache", ".hypothesis", ".ruff_cache", ".mypy_cache")


@dataclasses.dataclass(frozen=True)
class Installed:
    venv: Path
    work: Path  # an empty folder to run in: no source tree to import from
    env: dict[str, str]

    def bin(self, name: str) -> str:
        return str(self.venv / "bin" / name)

    def run(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
        return subprocess.run(args, cwd=self.work, env=self.env, capture_output=True, text=True,
                              timeout=timeout)


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Installed:
    base = tmp_path_factory.mktemp("install")
    src, dist, venv, work = base / "src", base / "dist", base / "venv", base / "work"
    shutil.copytree(ROOT, src, ignore=_NOT_SOURCE)
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env |= {"PIP_DISABLE_PIP_VERSION_CHECK": "1", "PIP_NO_INPUT": "1", "PYTHONIOENCODING": "utf-8"}

    def step(*cmd: str | Path, timeout: float = 240) -> None:
        res = subprocess.run([str(c) for c in cmd], cwd=base, env=env, capture_output=True, text=True,
                             timeout=timeout)
        assert res.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{res.stdout}\n{res.stderr}"

    step(sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", dist, src)
    wheels = list(dist.glob("amrbridge-*.whl"))
    assert len(wheels) == 1, wheels
    step(sys.executable, "-m", "venv", venv)
    step(venv / "bin" / "python", "-m", "pip", "install", "--quiet", wheels[0])
    return Installed(venv, work, env)


@pytest.mark.install
@pytest.mark.timeout(400)
def test_the_package_is_installed_not_linked(installed):
    res = installed.run(installed.bin("python"), "-c",
                        "import amrbridge, json, importlib.metadata as m; from amrbridge import resources; "
                        "from amrbridge.can.cia402 import od; "
                        "print(json.dumps([amrbridge.__file__, m.distribution('amrbridge').read_text("
                        "'direct_url.json'), [str(resources.dbc_file(n)) for n in resources.shipped_dbcs()], "
                        "str(od.DEFAULT_EDS)]))")
    assert res.returncode == 0, res.stderr
    module, direct_url, dbcs, eds = json.loads(res.stdout)
    site = installed.venv / "lib"
    assert Path(module).is_relative_to(site), module
    assert "editable" not in (direct_url or "")
    assert len(dbcs) == 3 and all(Path(p).is_relative_to(site) and Path(p).is_file() for p in dbcs)
    assert Path(eds).is_relative_to(site) and Path(eds).is_file()  # the cia402 profile's generic drive


@pytest.mark.install
@pytest.mark.timeout(400)
def test_the_unit_and_its_documentation_exist_after_install(installed):
    """The unit ships as ``share/doc/amrbridge/amrbridge.service``; its Documentation= points to the README
    under the prefix the README installs to (/opt/amrbridge): here, the fresh venv."""
    unit = installed.venv / "share" / "doc" / "amrbridge" / "amrbridge.service"
    text = unit.read_text()
    assert text == (ROOT / "config" / "amrbridge.service").read_text()
    docs = [line.split("=", 1)[1].split() for line in text.splitlines() if line.startswith("Documentation=")]
    uris = [u for line in docs for u in line]
    assert uris, "the unit names no Documentation="
    for uri in uris:
        assert uri.startswith("file:///opt/amrbridge/"), uri
        path = installed.venv / uri.removeprefix("file:///opt/amrbridge/")
        assert path.is_file(), f"{uri}: {path} not installed"


# Setpoint ids from each profile's id plan (README "CAN protocols"), for the nodes in each config:
# amr_drive SETPOINT_n = 0x100 + n; ODrive Set_Input_Vel = node << 5 | 0x0D; VESC SET_RPM = 3 << 8 | id (29-bit).
FRAMES_CASES = {
    "default": (None, {"101", "102"}),
    "odrive": ("config/mecanum.yaml", {f"{n << 5 | 0x0D:03X}" for n in (0, 1, 2, 3)}),
    "vesc": ("config/vesc_differential.yaml", {f"{3 << 8 | n:08X}" for n in (23, 24)}),
    "shipped-dbc": ("shipped", {"101", "102"}),
}


@pytest.mark.install
@pytest.mark.timeout(400)
@pytest.mark.parametrize("case", list(FRAMES_CASES))
def test_frames_from_the_installed_package(installed, case):
    """Same setpoints as the source tree prints, on the ids the profile's id plan gives."""
    config, ids = FRAMES_CASES[case]
    twist = ("--vx", "0.5", "--vy", "0", "--wz", "0.3")
    args: tuple[str, ...] = ()
    if config == "shipped":  # a YAML outside the tree that names the shipped DBC explicitly
        (installed.work / "shipped.yaml").write_text(
            "drive: {type: differential, wheel_radius: 0.1, wheel_separation: 0.5}\n"
            "can: {interface: virtual, channel: amr0}\n"
            "protocol: {profile: amr_drive, dbc: 'amrbridge:amr_drive.dbc'}\n")
        args = ("-c", str(installed.work / "shipped.yaml"))
    elif config is not None:
        shutil.copy(ROOT / config, installed.work / Path(config).name)
        args = ("-c", str(installed.work / Path(config).name))
    res = installed.run(installed.bin("amrbridge"), "frames", *args, *twist)
    assert res.returncode == 0, res.stderr
    src = subprocess.run([sys.executable, "-m", "amrbridge", "frames", *args, *twist], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert src.returncode == 0, src.stderr

    def frames(out: str) -> list[str]:  # candump lines without their timestamps
        return [line.split(") ", 1)[1] for line in out.splitlines() if line.startswith("(")]

    got = frames(res.stdout)
    assert got and got == frames(src.stdout)
    assert {f.split()[1].split("#")[0] for f in got} == ids


@pytest.mark.install
@pytest.mark.timeout(400)
def test_run_from_the_installed_package(installed):
    """``amrbridge run`` of the embedded default (its own port): the simulator's feedback arrives, a command
    from the installed ``amrbridge cmd`` moves the robot, ``pose --once`` sees it, SIGTERM exits 0."""
    res = installed.run(installed.bin("python"), "-c",
                        "from importlib.resources import files; print(files('amrbridge') / 'data' / 'default.yaml')")
    default = Path(res.stdout.strip())
    assert default.is_relative_to(installed.venv), default
    port = free_port()
    text = default.read_text()
    assert "tcp/127.0.0.1:7447" in text
    config = installed.work / "default.yaml"
    config.write_text(text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}"))
    endpoint = ("--connect", f"tcp/127.0.0.1:{port}")

    proc = subprocess.Popen([installed.bin("amrbridge"), "run", "--config", str(config), "--sim"],
                            cwd=installed.work, env=installed.env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    started = time.monotonic()
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True,
                              name="install-run-stdout")
    reader.start()

    def status(pattern: str) -> list[re.Match[str]]:
        return [m for m in map(re.compile(pattern).search, list(lines)) if m]

    try:
        assert wait_until(lambda: any(int(m[1]) > 0 for m in status(r"\| (\d+) frames/s \| running")), 30), \
            f"no running status line with feedback frames: {lines}"
        cmd = installed.run(installed.bin("amrbridge"), "cmd", *endpoint, "--vx", "0.4", "--for", "1")
        assert cmd.returncode == 0, cmd.stderr
        # 0.4 m/s for 1 s under max_acceleration 1.5 m/s²: x ≈ 0.35 m; the bound leaves room for a stalled loop
        assert wait_until(lambda: any(float(m[1]) > 0.1 for m in status(r"pose x=([-+]?\d+\.\d+) m")), 15), lines
        pose = installed.run(installed.bin("amrbridge"), "pose", *endpoint, "--once")
        assert pose.returncode == 0, pose.stderr
        assert json.loads(pose.stdout)["x"] > 0.1
        time.sleep(max(0.0, 3.0 - (time.monotonic() - started)))
        assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(5)
        proc.stdout.close()
        proc.stderr.close()

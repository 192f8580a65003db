"""Helpers for tests/test_zenoh_security.py: the shipped config/zenoh files, made loopback-only.

Every config built here comes from a file in ``config/zenoh/`` with only these changes: the listen or
connect endpoint gets a free ``127.0.0.1`` port, and file paths (credentials, certificates) are made
absolute, because zenoh opens them relative to the current working directory. Multicast and gossip
scouting are off in every shipped file and checked again here before a session is opened.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

REPO = Path(__file__).resolve().parents[1]
ZENOH_DIR = REPO / "config" / "zenoh"
CREDENTIALS = ZENOH_DIR / "credentials.txt"
MAKE_TEST_CA = ZENOH_DIR / "make_test_ca.sh"
PREFIX = "amr/r1"

_TLS = "transport/link/tls/"


def key(name: str) -> str:
    return f"{PREFIX}/{name}"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def insert(config: zenoh.Config, path: str, value: Any) -> None:
    """``insert_json5`` takes JSON5 text, so Python values go through ``json.dumps``."""
    config.insert_json5(path, json.dumps(value))


def get(config: zenoh.Config, path: str) -> Any:
    return json.loads(config.get_json(path))


def passwords() -> dict[str, str]:
    """``credentials.txt``: one ``user:password`` a line."""
    out = {}
    for line in CREDENTIALS.read_text().splitlines():
        if line.strip():
            user, _, password = line.partition(":")
            out[user] = password
    return out


def load(name: str) -> zenoh.Config:
    return zenoh.Config.from_file(str(ZENOH_DIR / name))


def _check_loopback(config: zenoh.Config) -> zenoh.Config:
    assert get(config, "scouting/multicast/enabled") is False
    assert get(config, "scouting/gossip/enabled") is False
    for endpoint in get(config, "listen/endpoints") + get(config, "connect/endpoints"):
        proto, _, rest = endpoint.partition("/")
        assert proto in ("tcp", "tls") and rest.rsplit(":", 1)[0] in ("127.0.0.1", "localhost"), endpoint
    return config


# --------------------------------------------------------------------------------------- configs


def router_acl_config(port: int) -> zenoh.Config:
    """``router_acl.json5`` listening on ``tcp/127.0.0.1:port``."""
    config = load("router_acl.json5")
    insert(config, "listen/endpoints", [f"tcp/127.0.0.1:{port}"])
    insert(config, "transport/auth/usrpwd/dictionary_file", str(CREDENTIALS))
    return _check_loopback(config)


def usrpwd_client_config(role: str, port: int, *, user: str | None = None, password: str | None = None,
                         no_credentials: bool = False) -> zenoh.Config:
    """``client_<role>.json5`` connecting to ``tcp/127.0.0.1:port``, optionally with other credentials."""
    config = load(f"client_{role}.json5")
    insert(config, "connect/endpoints", [f"tcp/127.0.0.1:{port}"])
    if no_credentials:
        insert(config, "transport/auth/usrpwd", {"user": None, "password": None})
    if user is not None:
        insert(config, "transport/auth/usrpwd/user", user)
    if password is not None:
        insert(config, "transport/auth/usrpwd/password", password)
    return _check_loopback(config)


def router_mtls_config(port: int, certs: Path) -> zenoh.Config:
    """``router_mtls.json5`` listening on ``tls/127.0.0.1:port`` with the certificates in *certs*."""
    config = load("router_mtls.json5")
    insert(config, "listen/endpoints", [f"tls/127.0.0.1:{port}"])
    insert(config, _TLS + "root_ca_certificate", str(certs / "ca.pem"))
    insert(config, _TLS + "listen_certificate", str(certs / "server.pem"))
    insert(config, _TLS + "listen_private_key", str(certs / "server.key"))
    return _check_loopback(config)


def mtls_client_config(role: str | None, port: int, certs: Path, *, trust: Path | None = None,
                       host: str = "127.0.0.1", enable_mtls: bool = True, protocol: str = "tls") -> zenoh.Config:
    """``client_mtls.json5`` with *role*'s certificate from *certs* (``None``: no certificate at all).

    *trust* is the folder whose ``ca.pem`` verifies the router (default: *certs*).
    """
    config = load("client_mtls.json5")
    insert(config, "connect/endpoints", [f"{protocol}/{host}:{port}"])
    if protocol != "tls":
        insert(config, "transport/link/protocols", [protocol])
    insert(config, _TLS + "root_ca_certificate", str((trust or certs) / "ca.pem"))
    insert(config, _TLS + "enable_mtls", enable_mtls)
    if role is None:
        insert(config, _TLS + "connect_certificate", None)
        insert(config, _TLS + "connect_private_key", None)
    else:
        insert(config, _TLS + "connect_certificate", str(certs / f"{role}.pem"))
        insert(config, _TLS + "connect_private_key", str(certs / f"{role}.key"))
    return _check_loopback(config)


# --------------------------------------------------------------------------------------- sessions


def open_bounded(config: zenoh.Config, timeout: float = 10.0) -> zenoh.Session:
    """``zenoh.open`` in a thread, bounded: re-raises zenoh's error, ``TimeoutError`` if it hangs.

    A session that opens after the deadline is closed by the thread itself.
    """
    result: dict[str, Any] = {}
    done = threading.Event()
    abandoned = threading.Event()

    def run() -> None:
        try:
            session = zenoh.open(config)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            result["error"] = exc
        else:
            result["session"] = session
            if abandoned.is_set():
                session.close()
        done.set()

    threading.Thread(target=run, name="zenoh-open", daemon=True).start()
    if not done.wait(timeout):
        abandoned.set()
        if done.is_set() and "session" in result:  # pragma: no cover - raced the deadline
            result["session"].close()
        raise TimeoutError(f"zenoh.open did not return within {timeout} s")
    if "error" in result:
        raise result["error"]
    return result["session"]


def open_router(make: Callable[[int], zenoh.Config], attempts: int = 5) -> tuple[zenoh.Session, int]:
    """A router on a free port (another process may take the port between the probe and the bind)."""
    last: Exception | None = None
    for _ in range(attempts):
        port = free_port()
        try:
            return open_bounded(make(port)), port
        except zenoh.ZError as exc:
            last = exc
    raise AssertionError(f"no router could listen on a free loopback port: {last}")


def transports(router: zenoh.Session) -> set[str]:
    """Zenoh ids of the sessions connected to *router*, from its own admin space (a local query)."""
    prefix = f"@/{router.zid()}/session/transport/unicast/"
    replies = router.get(prefix + "*", timeout=2.0)
    return {str(r.ok.key_expr)[len(prefix):] for r in replies if r.ok is not None}


class Inbox:
    """Collects ``(key, payload)`` of samples or of ``(payload, encoding, is_delete)`` bridge callbacks."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.items: list[tuple[str, bytes]] = []

    def add(self, key_expr: str, payload: bytes) -> None:
        with self._cond:
            self.items.append((key_expr, payload))
            self._cond.notify_all()

    def __call__(self, sample: zenoh.Sample) -> None:  # a subscriber callback (zenoh's thread)
        self.add(str(sample.key_expr), sample.payload.to_bytes())

    def payloads(self) -> list[bytes]:
        with self._cond:
            return [p for _, p in self.items]

    def wait_for(self, payload: bytes, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: any(p == payload for _, p in self.items), timeout)

    def wait_more(self, count: int, timeout: float) -> bool:
        """Wait until more than *count* items arrived; False after *timeout*."""
        with self._cond:
            return self._cond.wait_for(lambda: len(self.items) > count, timeout)


def publish_until(put: Callable[[], Any], inbox: Inbox, payload: bytes, timeout: float = 5.0) -> bool:
    """Call *put* until *payload* lands in *inbox*: declarations propagate asynchronously."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        put()
        if inbox.wait_for(payload, 0.05):
            return True
    return inbox.wait_for(payload, 0)


def query(session: zenoh.Session, key_expr: str, timeout: float = 2.0) -> list[tuple[str, bytes]]:
    """Every reply, unconsolidated, from every matching queryable (a forged one would show up too)."""
    replies = session.get(key_expr, timeout=timeout, target=zenoh.QueryTarget.ALL,
                          consolidation=zenoh.ConsolidationMode.NONE)
    return [(str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in replies if r.ok is not None]


def liveliness(session: zenoh.Session, key_expr: str, timeout: float = 2.0) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get(key_expr, timeout=timeout) if r.ok is not None]


# --------------------------------------------------------------------------------------- certificates


def ensure_openssl() -> str:
    path = shutil.which("openssl")
    if path is None:  # pragma: no cover - the machines come with it
        subprocess.run(["apt-get", "install", "-y", "openssl"], check=True, capture_output=True, timeout=300)
        path = shutil.which("openssl")
    assert path, "openssl is needed for the TLS tests"
    return path


def make_test_ca(directory: Path) -> subprocess.CompletedProcess[str]:
    ensure_openssl()
    return subprocess.run(["bash", str(MAKE_TEST_CA), str(directory)], check=True, capture_output=True,
                          text=True, timeout=60)


def cert_field(cert: Path, *args: str) -> str:
    return subprocess.run(["openssl", "x509", "-in", str(cert), "-noout", *args], check=True,
                          capture_output=True, text=True, timeout=10).stdout

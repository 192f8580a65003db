"""Zenoh session settings: the robot YAML's ``zenoh:`` mapping, turned into a ``zenoh.Config``.

Loopback by default, never multicast unless asked::

    zenoh:
      mode: peer                        # peer | client | router
      listen: [tcp/127.0.0.1:7447]      # default; [] listens nowhere
      connect: []                       # e.g. [tcp/127.0.0.1:7448]
      config_file: /etc/amrbridge/zenoh.json5   # optional, the user's own zenoh file
      key_prefix: amr/robot1            # optional; the service defaults to amr/<robot name>

Router mode is what ROS 2 nodes with rmw_zenoh expect on ``tcp/localhost:7447`` (the embedded default runs
the bridge as that router, so no ``rmw_zenohd`` is needed): a router must listen somewhere. Where an
``rmw_zenohd`` already runs, the bridge is a peer that connects to it (``config/ros2_rmw_zenohd.yaml``); a
router that cannot bind its port says so.

How :func:`build_config` merges a user file with the YAML:

* ``mode``, ``listen`` and ``connect`` from the YAML override the file when the YAML names them.
  When the YAML does not name them, the file's values are kept; if neither names them our defaults
  apply (peer, ``tcp/127.0.0.1:7447``, no connect). A file that sets no ``listen`` would otherwise
  get zenoh's built-in wildcard listener (``tcp/[::]:0``), so our loopback listener replaces it.
* Multicast scouting is switched off unless the user's file sets it explicitly (zenoh keeps unset
  options as ``null``, so ``get_json`` on the loaded file tells "unset" from "set").
* Gossip scouting is left as zenoh (or the user's file) has it. Gossip sends nothing by itself:
  it only travels over links that our explicit listen/connect endpoints opened, and it is how peers
  that reach the bridge through a router or another peer learn about each other. With the default
  loopback listener it can only ever advertise 127.0.0.1 locators. :func:`loopback_config`, for tests
  and CLI tools, switches gossip off as well so that every link is one the caller named.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import re
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from amrbridge import schema
from amrbridge.errors import ConfigError, LinkError
from amrbridge.schema import Checked, Invalid, Rule, one_of, spec

if TYPE_CHECKING:
    from amrbridge.yamldoc import YamlDoc

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_LISTEN",
    "MODES",
    "ZenohSettings",
    "build_config",
    "from_mapping",
    "init_logging",
    "has_access_control",
    "is_loopback_endpoint",
    "loopback_config",
    "unprotected_endpoints",
    "open_session",
    "parse_endpoint",
]

MODES = ("peer", "client", "router")
DEFAULT_LISTEN: tuple[str, ...] = ("tcp/127.0.0.1:7447",)

#: Protocols whose address is ``host:port``.
_IP_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
#: Protocols whose address is a path or a device name (no port).
_OTHER_PROTOCOLS = frozenset({"unixsock-stream", "unixpipe", "serial", "vsock"})
_LABEL = r"[A-Za-z0-9_](?:[A-Za-z0-9_-]*[A-Za-z0-9_])?"
_HOSTNAME = re.compile(rf"{_LABEL}(?:\.{_LABEL})*")

_MULTICAST_KEY = "scouting/multicast/enabled"
_GOSSIP_KEY = "scouting/gossip/enabled"

_log_lock = threading.Lock()
_log_done = False


def init_logging(level: str = "error") -> None:
    """Route zenoh's Rust logs to stderr once per process (``RUST_LOG`` wins over *level*)."""
    global _log_done
    with _log_lock:
        if not _log_done:
            zenoh.init_log_from_env_or(level)
            _log_done = True


def _endpoints(listen: bool) -> Rule:
    def check(value: tuple[str, ...]) -> bool | tuple[str, str]:
        for i, item in enumerate(value):
            try:
                parse_endpoint(item, path="", listen=listen)
            except ConfigError as exc:
                return f"[{i}]", exc.reason
            if item in value[:i]:
                return f"[{i}]", f"endpoint {item!r} is listed twice"
        return True
    return Rule("endpoints proto/host:port" + ("" if listen else " (port > 0)"), check)


def _key_expr(value: str) -> bool | str:
    try:
        check_key_prefix(value, path="")
    except ConfigError as exc:
        return exc.reason
    return True


@dataclass(frozen=True, slots=True)
class ZenohSettings(Checked):
    """The ``zenoh:`` section of the robot YAML, validated. Endpoint lists are tuples."""

    mode: str = spec("peer", rule=one_of(*MODES), doc="zenoh session mode")
    listen: tuple[str, ...] = spec(DEFAULT_LISTEN, rule=_endpoints(True),
                                   doc="endpoints to listen on; [] = nowhere (the default in client mode)")
    connect: tuple[str, ...] = spec((), rule=_endpoints(False),
                                    doc="endpoints to connect to (a router, or peers); client mode needs one")
    config_file: Path | None = spec(None, doc="the user's own zenoh json5 file (mode/listen/connect given here "
                                              "override it); relative to the YAML file")
    key_prefix: str | None = spec(None, rule=Rule("a plain zenoh key", _key_expr),
                                  doc="key space of this robot; null = amr/<robot.name>")
    #: Which of mode/listen/connect the YAML named (they then override the user's zenoh file).
    explicit: frozenset[str] = spec(frozenset(), internal=True, repr=False)

    def __post_init__(self) -> None:
        Checked.__post_init__(self)
        if self.mode == "client" and not self.connect and self.config_file is None:
            raise Invalid("client mode needs at least one connect endpoint (multicast scouting is off)",
                          path="connect")
        if self.mode == "router" and not self.listen and self.config_file is None:
            raise Invalid("router mode needs at least one listen endpoint (ROS 2 nodes look for their router "
                          "on tcp/localhost:7447)", path="listen")

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any] | None, path: str = "zenoh", *,
                     base_dir: str | Path | None = None) -> ZenohSettings:
        return from_mapping(m, path, base_dir=base_dir)

    def as_dict(self) -> dict[str, Any]:
        """Plain data for the effective-config JSON."""
        return {
            "mode": self.mode,
            "listen": list(self.listen),
            "connect": list(self.connect),
            "config_file": str(self.config_file) if self.config_file is not None else None,
            "key_prefix": self.key_prefix,
        }


def parse_endpoint(text: Any, *, path: str, listen: bool = True) -> str:
    """Check ``proto/address[?metadata][#config]``; return the endpoint unchanged.

    IP protocols need ``host:port`` (IPv6 in brackets); port 0 is allowed only for listening.
    """
    if not isinstance(text, str):
        raise ConfigError(f"expected an endpoint string like 'tcp/127.0.0.1:7447', got {text!r}", path=path)
    if not text or text != text.strip():
        raise ConfigError(f"endpoint {text!r} is empty or has surrounding spaces", path=path)
    proto, sep, rest = text.partition("/")
    if not sep or not proto or not rest:
        raise ConfigError(f"endpoint {text!r} is not of the form proto/addr:port", path=path)
    if proto not in _IP_PROTOCOLS and proto not in _OTHER_PROTOCOLS:
        known = ", ".join(sorted(_IP_PROTOCOLS | _OTHER_PROTOCOLS))
        raise ConfigError(f"endpoint {text!r}: unknown protocol {proto!r} (known: {known})", path=path)
    address = rest.split("#", 1)[0].split("?", 1)[0]
    if not address:
        raise ConfigError(f"endpoint {text!r} has no address", path=path)
    if proto in _OTHER_PROTOCOLS:
        return text
    host, colon, port_text = address.rpartition(":")
    if not colon or not host:
        raise ConfigError(f"endpoint {text!r}: expected addr:port after '{proto}/'", path=path)
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ConfigError(f"endpoint {text!r}: port {port_text!r} is not a number in 0..65535", path=path)
    if int(port_text) == 0 and not listen:
        raise ConfigError(f"endpoint {text!r}: cannot connect to port 0", path=path)
    if host.startswith("["):
        if not host.endswith("]"):
            raise ConfigError(f"endpoint {text!r}: unclosed '[' in IPv6 address", path=path)
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise ConfigError(f"endpoint {text!r}: {host[1:-1]!r} is not an IPv6 address",
                              path=path) from None
    elif ":" in host:
        raise ConfigError(f"endpoint {text!r}: IPv6 addresses must be written in brackets", path=path)
    elif not _HOSTNAME.fullmatch(host):
        raise ConfigError(f"endpoint {text!r}: {host!r} is not a host name or address", path=path)
    return text


def _endpoint_list(value: Any, *, path: str, listen: bool) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ConfigError(f"expected a list of endpoints, got {value!r}", path=path)
    out = tuple(parse_endpoint(item, path=f"{path}[{i}]", listen=listen) for i, item in enumerate(value))
    for i, item in enumerate(out):
        if item in out[:i]:
            raise ConfigError(f"endpoint {item!r} is listed twice", path=f"{path}[{i}]")
    return out


def check_key_prefix(value: Any, *, path: str) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"expected a non-empty key expression like 'amr/robot1', got {value!r}", path=path)
    bad = sorted(set(value) & set("*$?#"))
    if bad or value.startswith("/") or value.endswith("/") or "//" in value or value != value.strip():
        raise ConfigError(
            f"{value!r} is not a plain zenoh key (no leading/trailing '/', no empty chunks, "
            f"no wildcards or '?#$')", path=path)
    return value


def from_mapping(m: Mapping[str, Any] | None, path: str = "zenoh", *,
                 base_dir: str | Path | None = None, doc: YamlDoc | None = None) -> ZenohSettings:
    """Validate the ``zenoh:`` mapping (``None`` means the section is absent: all defaults).

    The keys are declared once, on :class:`ZenohSettings`; the schema loader reads them. A relative
    ``config_file`` is resolved against *base_dir* (the robot YAML's folder) when given. Errors are
    :class:`ConfigError` naming the path, e.g. ``zenoh.listen[1]`` (and the file and line with *doc*).
    """
    settings = schema.build(ZenohSettings, m, path, doc, base_dir=None if base_dir is None else Path(base_dir))
    named = frozenset(k for k in ("mode", "listen", "connect") if isinstance(m, Mapping) and k in m)
    listen = () if settings.mode == "client" and "listen" not in named else settings.listen
    return replace(settings, listen=listen, explicit=named)


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    # insert_json5 takes JSON5 *text*: a Python str must be quoted, hence json.dumps.
    config.insert_json5(key, json.dumps(value))


def _load_user_file(settings: ZenohSettings) -> zenoh.Config:
    assert settings.config_file is not None
    source = str(settings.config_file)
    if not settings.config_file.is_file():
        raise ConfigError(f"zenoh config file {source!r} does not exist", path="zenoh.config_file")
    try:
        return zenoh.Config.from_file(source)
    except zenoh.ZError as err:
        raise ConfigError(f"zenoh rejected {source!r}: {err}", path="zenoh.config_file",
                          source=source) from err


def build_config(settings: ZenohSettings) -> zenoh.Config:
    """The ``zenoh.Config`` for *settings*: the user's file (if any), then our overrides."""
    init_logging()
    if settings.config_file is None:
        config = zenoh.Config()
        from_file = False
    else:
        config = _load_user_file(settings)
        from_file = True
    default_listen = zenoh.Config().get_json("listen/endpoints")
    try:
        if not from_file or "mode" in settings.explicit:
            _insert(config, "mode", settings.mode)
        file_sets_listen = from_file and config.get_json("listen/endpoints") != default_listen
        if "listen" in settings.explicit or not file_sets_listen:
            _insert(config, "listen/endpoints", list(settings.listen))
        if not from_file or "connect" in settings.explicit:
            _insert(config, "connect/endpoints", list(settings.connect))
        if json.loads(config.get_json(_MULTICAST_KEY)) is not True:
            _insert(config, _MULTICAST_KEY, False)
    except zenoh.ZError as err:  # zenoh's own endpoint parser is stricter in places than ours
        raise ConfigError(f"zenoh rejected the settings: {err}", path="zenoh") from err
    return config


def _is_loopback_endpoint(endpoint: str) -> bool:
    proto, _, rest = endpoint.partition("/")
    if proto == "unixsock-stream":
        return True
    if proto not in _IP_PROTOCOLS:
        return False
    host = rest.split("#", 1)[0].split("?", 1)[0].rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


#: Whether an endpoint only reaches this machine (the rule loopback_config enforces; the CLI's warning uses it).
is_loopback_endpoint = _is_loopback_endpoint


def loopback_config(mode: str = "peer", listen: Sequence[str] = (),
                    connect: Sequence[str] = ()) -> zenoh.Config:
    """A config that can only talk on loopback: exactly these endpoints, no multicast, no gossip.

    For tests and CLI tools. Every endpoint must be ``tcp/127.x.x.x:PORT``, ``tcp/[::1]:PORT``,
    ``tcp/localhost:PORT`` or ``unixsock-stream/PATH``; ``listen=()`` listens nowhere.
    """
    init_logging()
    if mode not in MODES:
        raise ConfigError(f"expected one of {', '.join(MODES)}, got {mode!r}", path="mode")
    for name, endpoints, is_listen in (("listen", listen, True), ("connect", connect, False)):
        checked = _endpoint_list(endpoints, path=name, listen=is_listen)
        for i, endpoint in enumerate(checked):
            if not _is_loopback_endpoint(endpoint):
                raise ConfigError(f"endpoint {endpoint!r} is not a loopback endpoint", path=f"{name}[{i}]")
    config = zenoh.Config()
    _insert(config, "mode", mode)
    _insert(config, "listen/endpoints", list(listen))
    _insert(config, "connect/endpoints", list(connect))
    _insert(config, _MULTICAST_KEY, False)
    _insert(config, _GOSSIP_KEY, False)
    return config


def has_access_control(config: zenoh.Config) -> bool:
    """The config authenticates its sessions (usrpwd, TLS certificates) or a router enforces an ACL."""
    def get(key: str) -> Any:
        try:
            return json.loads(config.get_json(key))
        except Exception:  # noqa: BLE001 - a key this zenoh version does not know
            return None
    return bool(get("transport/auth/usrpwd/user") or get("transport/link/tls/connect_certificate")
                or get("transport/link/tls/root_ca_certificate") or get("access_control/enabled"))


def unprotected_endpoints(config: zenoh.Config) -> list[str]:
    """The listen and connect endpoints that leave this machine, when nothing controls who may use them."""
    endpoints: list[str] = []
    for key in ("listen/endpoints", "connect/endpoints"):
        try:
            value = json.loads(config.get_json(key)) or []
        except (zenoh.ZError, ValueError):
            value = []
        endpoints += [e for e in value if isinstance(e, str)]  # (a per-mode mapping is the user's own file)
    remote = [e for e in endpoints if not _is_loopback_endpoint(e)]
    return [] if not remote or has_access_control(config) else remote


def open_session(settings: ZenohSettings | zenoh.Config) -> zenoh.Session:
    """Open a session (blocking; a few ms, longer in client mode while it connects).

    Raises :class:`LinkError` naming the endpoints when zenoh cannot open it (port taken, nothing to
    connect to in client mode, ...). ``err.endpoints`` holds the listen + connect endpoints tried.
    From asyncio, call it as ``await asyncio.to_thread(open_session, settings)``.
    """
    config = settings if isinstance(settings, zenoh.Config) else build_config(settings)
    remote = unprotected_endpoints(config)
    if remote:  # accepted (a robot is reached over its network), but said
        log.warning("zenoh endpoint(s) %s are not loopback and nothing authenticates the session (no usrpwd, TLS "
                    "or access control): anyone on that network can command this robot (config/zenoh/README.md)",
                    ", ".join(remote))
    try:
        listen = json.loads(config.get_json("listen/endpoints"))
        connect = json.loads(config.get_json("connect/endpoints"))
        mode = json.loads(config.get_json("mode")) or "peer"
    except (zenoh.ZError, ValueError):  # pragma: no cover - keys always exist
        listen, connect, mode = [], [], "?"
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        where = f"mode={mode} listen={listen} connect={connect}"
        hint = ""
        if "Address already in use" in str(err):
            hint = (" — another process listens there already; if it is a Zenoh router (rmw_zenohd), connect to "
                    "it instead: zenoh: {mode: peer, connect: [tcp/127.0.0.1:7447], listen: [tcp/127.0.0.1:0]} "
                    "(config/ros2_rmw_zenohd.yaml)")
        exc = LinkError(f"cannot open zenoh session ({where}): {err}{hint}")
        exc.endpoints = {"listen": listen, "connect": connect}  # type: ignore[attr-defined]
        raise exc from err

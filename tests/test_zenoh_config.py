"""Zenoh settings, config building and loopback sessions.

Every session here listens or connects on 127.0.0.1 only, with multicast scouting off.
"""

from __future__ import annotations

import asyncio
import json
import socket
import threading
from pathlib import Path

import pytest
import zenoh

from amrbridge.errors import ConfigError, LinkError
from amrbridge.transport import (
    ZenohSettings,
    build_config,
    from_mapping,
    init_logging,
    loopback_config,
    open_session,
    parse_endpoint,
)
from tests.helpers import wait_until

MULTICAST = "scouting/multicast/enabled"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get(config: zenoh.Config, key: str):
    """``Config.get_json`` returns JSON text, not a Python value."""
    return json.loads(config.get_json(key))


@pytest.fixture
def peer_and_client():
    """A peer listening on a free 127.0.0.1 port and a client connected to it."""
    for _ in range(5):
        port = free_port()
        try:
            peer = open_session(loopback_config("peer", listen=[f"tcp/127.0.0.1:{port}"]))
            break
        except LinkError:  # someone took the port between free_port() and open
            continue
    else:  # pragma: no cover
        pytest.fail("no free loopback port")
    client = open_session(loopback_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        yield peer, client, port
    finally:
        client.close()
        peer.close()


# ----------------------------------------------------------------------------- settings


def test_defaults():
    s = from_mapping(None)
    assert s == ZenohSettings()
    assert s.mode == "peer"
    assert s.listen == ("tcp/127.0.0.1:7447",)
    assert s.connect == ()
    assert s.config_file is None
    assert s.key_prefix is None
    assert from_mapping({}) == s


def test_full_mapping(tmp_path):
    s = from_mapping({"mode": "client", "listen": [], "connect": ["tcp/127.0.0.1:7448", "tcp/[::1]:7448"],
                      "config_file": "zenoh.json5", "key_prefix": "amr/robot1"}, base_dir=tmp_path)
    assert s.mode == "client"
    assert s.listen == ()
    assert s.connect == ("tcp/127.0.0.1:7448", "tcp/[::1]:7448")
    assert s.config_file == tmp_path / "zenoh.json5"
    assert s.key_prefix == "amr/robot1"
    assert s.explicit == {"mode", "listen", "connect"}
    assert s.as_dict()["connect"] == ["tcp/127.0.0.1:7448", "tcp/[::1]:7448"]


def test_client_listens_nowhere_by_default():
    s = from_mapping({"mode": "client", "connect": ["tcp/127.0.0.1:7447"]})
    assert s.listen == ()


@pytest.mark.parametrize(("mapping", "path"), [
    ({"listen": ["tcp/127.0.0.1:7447", "tcp/127.0.0.1"]}, "zenoh.listen[1]"),
    ({"listen": ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:99999"]}, "zenoh.listen[1]"),
    ({"listen": ["127.0.0.1:7447"]}, "zenoh.listen[0]"),
    ({"listen": ["bogus/127.0.0.1:7447"]}, "zenoh.listen[0]"),
    ({"listen": ["tcp/:7447"]}, "zenoh.listen[0]"),
    ({"listen": ["tcp/::1:7447"]}, "zenoh.listen[0]"),
    ({"listen": ["tcp/[::zz]:7447"]}, "zenoh.listen[0]"),
    ({"listen": ["tcp/local host:7447"]}, "zenoh.listen[0]"),
    ({"listen": ["tcp/127.0.0.1:74x7"]}, "zenoh.listen[0]"),
    ({"listen": [" tcp/127.0.0.1:7447"]}, "zenoh.listen[0]"),
    ({"listen": [7447]}, "zenoh.listen[0]"),
    ({"listen": ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7447"]}, "zenoh.listen[1]"),
    ({"listen": "tcp/127.0.0.1:7447"}, "zenoh.listen"),
    ({"connect": ["tcp/127.0.0.1:0"]}, "zenoh.connect[0]"),
    ({"connect": ["tcp/127.0.0.1:7447", None]}, "zenoh.connect[1]"),
    ({"mode": "server"}, "zenoh.mode"),
    ({"mode": "client"}, "zenoh.connect"),
    ({"lisen": []}, "zenoh.lisen"),
    ({"key_prefix": "amr/*"}, "zenoh.key_prefix"),
    ({"key_prefix": "/amr"}, "zenoh.key_prefix"),
    ({"key_prefix": "amr//x"}, "zenoh.key_prefix"),
    ({"key_prefix": 3}, "zenoh.key_prefix"),
    ({"config_file": 3}, "zenoh.config_file"),
])
def test_bad_settings_name_the_path(mapping, path):
    with pytest.raises(ConfigError) as info:
        from_mapping(mapping)
    assert info.value.path == path
    assert str(info.value).startswith(f"{path}: ")


def test_bad_section_type():
    with pytest.raises(ConfigError) as info:
        from_mapping(["peer"], path="robots[0].zenoh")
    assert info.value.path == "robots[0].zenoh"


@pytest.mark.parametrize("endpoint", [
    "tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:0", "udp/127.0.0.1:7447",
    "tcp/127.0.0.1:7447?prio=6-7", "tcp/127.0.0.1:7447#iface=lo", "unixsock-stream//tmp/amr.sock",
])
def test_good_endpoints(endpoint):
    assert parse_endpoint(endpoint, path="x") == endpoint


# ----------------------------------------------------------------------------- build_config


def test_built_config_is_loopback_without_multicast():
    config = build_config(from_mapping(None))
    assert get(config, MULTICAST) is False
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(config, "connect/endpoints") == []
    assert get(config, "mode") == "peer"


@pytest.mark.parametrize("mapping", [
    None,
    {"mode": "client", "connect": ["tcp/127.0.0.1:7447"]},
    {"mode": "router", "listen": ["tcp/127.0.0.1:7447"]},
    {"listen": []},
    {"listen": ["unixsock-stream//tmp/amrbridge-test.sock"], "connect": ["tcp/127.0.0.1:7448"]},
])
def test_multicast_is_off_in_every_config_we_build(mapping):
    assert get(build_config(from_mapping(mapping)), MULTICAST) is False


@pytest.mark.parametrize("mode", ["peer", "client", "router"])
def test_loopback_config(mode):
    config = loopback_config(mode, listen=["tcp/127.0.0.1:0"], connect=["tcp/localhost:7447"])
    assert get(config, MULTICAST) is False
    assert get(config, "scouting/gossip/enabled") is False
    assert get(config, "mode") == mode
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert get(config, "connect/endpoints") == ["tcp/localhost:7447"]
    # listen=() listens nowhere (not zenoh's wildcard default)
    assert get(loopback_config(mode), "listen/endpoints") == []


@pytest.mark.parametrize(("kwargs", "path"), [
    ({"listen": ["tcp/0.0.0.0:7447"]}, "listen[0]"),
    ({"listen": ["tcp/[::]:7447"]}, "listen[0]"),
    ({"connect": ["tcp/127.0.0.1:7447", "tcp/robot.example:7447"]}, "connect[1]"),
    ({"listen": ["tcp/127.0.0.1"]}, "listen[0]"),
    ({"mode": "gateway"}, "mode"),
])
def test_loopback_config_refuses_other_addresses(kwargs, path):
    with pytest.raises(ConfigError) as info:
        loopback_config(**kwargs)
    assert info.value.path == path


def write_json5(path: Path, body: str) -> Path:
    path.write_text(body)
    return path


def test_user_file_values_are_kept(tmp_path):
    port = free_port()
    user = write_json5(tmp_path / "zenoh.json5", f"""
    // the user's own zenoh configuration
    {{
      mode: "peer",
      listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},
      connect: {{ endpoints: ["tcp/127.0.0.1:{port + 1}"] }},
      scouting: {{ gossip: {{ enabled: false }} }},
      queries_default_timeout: 1234,
      metadata: {{ name: "robot1" }},
    }}""")
    config = build_config(from_mapping({"config_file": str(user)}))
    assert get(config, "listen/endpoints") == [f"tcp/127.0.0.1:{port}"]
    assert get(config, "connect/endpoints") == [f"tcp/127.0.0.1:{port + 1}"]
    assert get(config, "scouting/gossip/enabled") is False
    assert get(config, "queries_default_timeout") == 1234
    assert get(config, "metadata") == {"name": "robot1"}
    assert get(config, MULTICAST) is False


def test_yaml_overrides_user_file_when_it_names_a_value(tmp_path):
    user = write_json5(tmp_path / "zenoh.json5", """{
      mode: "client",
      listen: { endpoints: ["tcp/127.0.0.1:17001"] },
      connect: { endpoints: ["tcp/127.0.0.1:17002"] },
    }""")
    config = build_config(from_mapping({"config_file": str(user), "mode": "peer",
                                        "listen": ["tcp/127.0.0.1:17003"], "connect": []}))
    assert get(config, "mode") == "peer"
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:17003"]
    assert get(config, "connect/endpoints") == []
    # ... and keeps the file's where the YAML is silent
    config = build_config(from_mapping({"config_file": str(user), "listen": []}))
    assert get(config, "mode") == "client"
    assert get(config, "connect/endpoints") == ["tcp/127.0.0.1:17002"]


def test_user_file_without_listen_gets_our_loopback_listener(tmp_path):
    user = write_json5(tmp_path / "zenoh.json5", '{ metadata: { name: "robot1" } }')
    config = build_config(from_mapping({"config_file": str(user)}))
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:7447"]  # not zenoh's tcp/[::]:0
    assert get(config, MULTICAST) is False


def test_user_file_decides_multicast_only_when_explicit(tmp_path):
    off = write_json5(tmp_path / "off.json5", json.dumps({"scouting": {"multicast": {"enabled": False}}}))
    assert get(build_config(from_mapping({"config_file": str(off)})), MULTICAST) is False
    # A file that switches it on keeps it on. Built only: no session is opened with this config.
    on = write_json5(tmp_path / "on.json5", json.dumps({"scouting": {"multicast": {"enabled": True}}}))
    assert get(build_config(from_mapping({"config_file": str(on)})), MULTICAST) is True


def test_missing_or_bad_user_file(tmp_path):
    with pytest.raises(ConfigError) as info:
        build_config(from_mapping({"config_file": str(tmp_path / "nope.json5")}))
    assert info.value.path == "zenoh.config_file"
    bad = write_json5(tmp_path / "bad.json5", '{ mode: "bogus" }')
    with pytest.raises(ConfigError) as info:
        build_config(from_mapping({"config_file": str(bad)}))
    assert info.value.path == "zenoh.config_file"
    assert "bogus" in str(info.value)


def test_init_logging_twice():
    init_logging()
    init_logging("debug")


# ----------------------------------------------------------------------------- sessions


def test_peer_and_client_exchange_a_put(peer_and_client):
    peer, client, _port = peer_and_client
    got: list[tuple[str, bytes, str]] = []
    arrived = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:  # runs on a zenoh thread, not the caller's
        got.append((str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding)))
        arrived.set()

    sub = peer.declare_subscriber("amr/test/cmd_vel", on_sample)
    try:
        pub = client.declare_publisher("amr/test/cmd_vel", encoding=zenoh.Encoding.APPLICATION_JSON)
        # Declarations propagate asynchronously: publish until the first sample lands.
        assert wait_until(lambda: (pub.put(b'{"vx":0.5}'), arrived.wait(0.05))[1])
        assert got[0] == ("amr/test/cmd_vel", b'{"vx":0.5}', "application/json")
        arrived.clear()
        client.put("amr/test/cmd_vel", b"\x00\x01\x00\x00")  # no encoding: zenoh's default
        assert arrived.wait(5)
        assert got[-1][2] == "zenoh/bytes"
        pub.undeclare()
    finally:
        sub.undeclare()


def test_open_session_from_settings(tmp_path):
    port = free_port()
    settings = from_mapping({"listen": [f"tcp/127.0.0.1:{port}"]})
    with open_session(settings) as server:
        client = open_session(from_mapping({"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"]}))
        try:
            assert wait_until(lambda: bool(client.info.peers_zid()))
            assert [str(z) for z in client.info.peers_zid()] == [str(server.zid())]
        finally:
            client.close()
    assert server.is_closed()


def test_session_from_user_file_listens_where_the_file_says(tmp_path):
    port = free_port()
    user = write_json5(tmp_path / "zenoh.json5", f'{{ listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }} }}')
    with (open_session(from_mapping({"config_file": str(user)})) as server,
          open_session(loopback_config("client", connect=[f"tcp/127.0.0.1:{port}"])) as client):
        assert [str(z) for z in client.info.peers_zid()] == [str(server.zid())]


def test_port_taken_is_a_link_error(peer_and_client):
    _peer, _client, port = peer_and_client
    with pytest.raises(LinkError) as info:
        open_session(from_mapping({"listen": [f"tcp/127.0.0.1:{port}"]}))
    assert f"tcp/127.0.0.1:{port}" in str(info.value)
    assert info.value.endpoints["listen"] == [f"tcp/127.0.0.1:{port}"]
    assert isinstance(info.value, OSError)


def test_client_with_nothing_to_connect_to_is_a_link_error():
    port = free_port()
    with pytest.raises(LinkError) as info:
        open_session(from_mapping({"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"]}))
    assert f"tcp/127.0.0.1:{port}" in str(info.value)


def test_queryable_and_liveliness(peer_and_client):
    """The API shapes the service relies on: queryable replies and liveliness tokens."""
    peer, client, _port = peer_and_client

    def on_query(query: zenoh.Query) -> None:
        query.reply(query.key_expr, b'{"mode":"peer"}', encoding=zenoh.Encoding.APPLICATION_JSON)

    queryable = peer.declare_queryable("amr/test/config", on_query)
    events: list[zenoh.SampleKind] = []
    watcher = client.liveliness().declare_subscriber("amr/test/alive", lambda s: events.append(s.kind),
                                                     history=True)
    try:
        def ask():
            return [r.ok for r in client.get("amr/test/config", timeout=1.0) if r.ok is not None]

        assert wait_until(lambda: bool(ask()))
        reply = ask()[0]
        assert (str(reply.key_expr), reply.payload.to_bytes(), str(reply.encoding)) == \
            ("amr/test/config", b'{"mode":"peer"}', "application/json")
        token = peer.liveliness().declare_token("amr/test/alive")
        assert wait_until(lambda: zenoh.SampleKind.PUT in events)
        token.undeclare()
        assert wait_until(lambda: zenoh.SampleKind.DELETE in events)
    finally:
        watcher.undeclare()
        queryable.undeclare()


async def test_callback_to_asyncio_queue(peer_and_client):
    """Callbacks run on zenoh's threads: hand samples to the loop with call_soon_threadsafe."""
    peer, client, _port = peer_and_client
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[bytes] = asyncio.Queue()
    sub = peer.declare_subscriber(
        "amr/test/estop", lambda s: loop.call_soon_threadsafe(queue.put_nowait, s.payload.to_bytes()))
    try:
        for _ in range(100):
            client.put("amr/test/estop", b"{}")
            try:
                assert await asyncio.wait_for(queue.get(), 0.05) == b"{}"
                break
            except TimeoutError:
                continue
        else:  # pragma: no cover
            pytest.fail("no sample reached the event loop")
    finally:
        sub.undeclare()


def test_a_remote_endpoint_without_access_control_is_accepted_with_a_warning(caplog, monkeypatch):
    import logging

    import zenoh

    from amrbridge.transport.zenoh_config import unprotected_endpoints

    cfg = zenoh.Config()
    cfg.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0", "tcp/192.0.2.7:7447"]')  # TEST-NET: never opened
    assert unprotected_endpoints(cfg) == ["tcp/192.0.2.7:7447"]
    cfg.insert_json5("transport/auth/usrpwd/user", '"robot"')  # an authenticated session: nothing to say
    assert unprotected_endpoints(cfg) == []
    loop_only = zenoh.Config()
    loop_only.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    assert unprotected_endpoints(loop_only) == []
    # open_session says it and opens anyway; zenoh.open is stubbed: no traffic ever leaves loopback in a test
    from amrbridge.transport import zenoh_config

    opened = []
    monkeypatch.setattr(zenoh_config.zenoh, "open", lambda config: opened.append(config) or "session")
    remote = zenoh.Config()
    remote.insert_json5("connect/endpoints", '["tcp/192.0.2.7:7447"]')
    with caplog.at_level(logging.WARNING, logger="amrbridge.transport.zenoh_config"):
        assert zenoh_config.open_session(remote) == "session"
    assert opened == [remote]
    assert any("192.0.2.7" in r.getMessage() and "not loopback" in r.getMessage() for r in caplog.records)

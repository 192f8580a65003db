"""Test helpers: free loopback ports, unique virtual-bus channels, robot configs rewritten for a test."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import socket
import time
import uuid
from collections.abc import Callable
from pathlib import Path

from amrbridge.config import Config, load_config

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_config(path: str | Path | None = None, *, port: int | None = None, channel: str | None = None,
                **control: float) -> Config:
    """A robot config on its own virtual channel and its own loopback Zenoh port."""
    cfg = load_config(path)
    can = dataclasses.replace(cfg.can, interface="virtual", channel=channel or f"t-{uuid.uuid4().hex[:10]}")
    zen = dataclasses.replace(cfg.zenoh, mode="peer", listen=(f"tcp/127.0.0.1:{port or free_port()}",),
                              connect=())
    ctl = dataclasses.replace(cfg.control, **control) if control else cfg.control
    return dataclasses.replace(cfg, can=can, zenoh=zen, control=ctl)


test_config.__test__ = False  # a helper, not a test


def wait_until(predicate: Callable[[], object], timeout: float = 15.0, step: float = 0.01) -> bool:
    """Poll ``predicate`` (from a plain thread) until it is true or ``timeout`` s passed; its last verdict.
    The bound is generous: it only costs time when the test is failing anyway."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return bool(predicate())


async def wait_for(pred: Callable[[], object], timeout: float, what: str) -> None:
    """Poll ``pred`` on the running loop until it is true; AssertionError naming ``what`` after ``timeout`` s
    (a generous bound: the condition is the event, no bare sleeps)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not pred():
        if loop.time() > end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.02)


async def poll_in_thread(fetch: Callable[[], list], pred: Callable[[list], object], timeout: float,
                         what: str) -> list:
    """Call the blocking ``fetch`` (a liveliness or queryable get) in a thread until ``pred`` holds for what it
    returned; that list. A token reaches a peer some time after it is declared, later still through a router
    and on a loaded machine: one get can come back empty although the token is there a moment later."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while True:
        got = await asyncio.to_thread(fetch)
        if pred(got):
            return got
        if loop.time() > end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}; last got {got}")
        await asyncio.sleep(0.1)


@contextlib.asynccontextmanager
async def running_bridge(cfg: Config, *, simulate: bool = True, timeout: float = 15.0):
    """A Bridge (with its simulated drives) entered, running and ``running``; stopped and awaited after."""
    from amrbridge import Bridge
    from amrbridge.service import State

    async with Bridge(cfg, simulate=simulate) as bridge:
        runner = asyncio.create_task(bridge.run())
        try:
            await wait_for(lambda: bridge.state is State.RUNNING, timeout, "running")
            yield bridge
        finally:
            bridge.stop()
            await runner


def without_limits(path: str | Path) -> str:
    """A shipped config's YAML text without its ``limits:`` section (the shipped configs carry realistic
    limits; a test that checks geometry alone, or adds the limits it needs, starts from this)."""
    import yaml

    data = yaml.safe_load(Path(path).read_text())
    data.pop("limits", None)
    return yaml.safe_dump(data, sort_keys=False)



def query_set_pose(peer, payload: bytes | str | None, *, encoding=None, timeout: float = 10.0) -> dict:
    """One ``…/set_pose`` query from ``peer`` (anything with a zenoh ``session`` and a key ``prefix``) and its one
    reply, decoded (blocking: run it in a thread). ``encoding`` defaults to JSON; no payload sends none."""
    import json

    import zenoh

    extra = {} if payload is None else {"payload": payload, "encoding": encoding or zenoh.Encoding.APPLICATION_JSON}
    replies = [r.ok for r in peer.session.get(f"{peer.prefix}/set_pose", timeout=timeout, **extra)
               if r.ok is not None]
    assert len(replies) == 1, replies
    return json.loads(replies[0].payload.to_bytes())


class ZenohClient:
    """An in-test Zenoh client session (plain zenoh) to the bridge on ``port``: publishers on ``…/cmd_vel`` and
    ``…/estop``, queries (:meth:`get`). ``poses``: subscribed to ``…/pose``, collected in :attr:`poses`;
    ``stamped``: timestamping on, as the CLI's sessions; ``wait`` [s]: connect again until the bridge listens
    (a daemon still starting). ``tests/test_bridge_e2e.Client`` and ``tests/abuse/harness.Peer`` are its two
    presets."""

    def __init__(self, port: int, prefix: str, *, poses: bool = False, stamped: bool = False,
                 wait: float = 0.0) -> None:
        import threading

        import zenoh

        from amrbridge.transport.zenoh_config import loopback_config

        config = loopback_config("client", connect=[f"tcp/127.0.0.1:{port}"])
        if stamped:
            config.insert_json5("timestamping/enabled", "true")
        deadline = time.monotonic() + wait
        while True:
            try:
                self.session = zenoh.open(config)
                break
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.prefix = prefix
        self.cmd = self.session.declare_publisher(f"{prefix}/cmd_vel", encoding=zenoh.Encoding.APPLICATION_JSON)
        self.estop = self.session.declare_publisher(f"{prefix}/estop", encoding=zenoh.Encoding.APPLICATION_JSON)
        self.poses: list[dict] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(f"{prefix}/pose", self._on_pose) if poses else None

    def _on_pose(self, sample) -> None:
        import json

        with self._lock:
            self.poses.append(json.loads(sample.payload.to_bytes()))

    def move(self, vx: float = 0.2, wz: float = 0.0) -> None:
        import json

        self.cmd.put(json.dumps({"vx": vx, "vy": 0.0, "wz": wz}))

    def get(self, key: str, timeout: float = 5.0) -> dict:
        """The first reply to a query on ``…/<key>``, decoded, as soon as it comes — not when the query is
        finalised, which a busy bridge may delay to the timeout (AssertionError when no reply comes)."""
        import json

        for r in self.session.get(f"{self.prefix}/{key}", timeout=timeout):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
        raise AssertionError(f"no reply on {key}")

    def status(self) -> dict:
        return self.get("status")

    def close(self) -> None:
        for e in (self._sub, self.cmd, self.estop):
            if e is not None:
                e.undeclare()
        self.session.close()

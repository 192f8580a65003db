"""``amrbridge record OUT.mcap``: what a robot publishes and receives on Zenoh, into a rosbag2 MCAP file.

Subscribes to ``<prefix>/{pose,odom,wheels,status,cmd_vel,estop}`` (``--topics`` picks some) as a Zenoh
client and writes each sample as the ROS 2 message listed in :mod:`amrbridge.bag` — ``…/pose`` as
``geometry_msgs/PoseStamped`` (frame from the bridge's ``…/config``, else ``odom``), ``…/odom`` as the
bridge's ``nav_msgs/Odometry``, commands as ``geometry_msgs/Twist``, status, wheels and e-stop samples as
``std_msgs/String``. Samples that do not decode (a garbage command, a truncated CDR) are counted in
``bad`` and not written. Until Ctrl-C / SIGTERM or ``--duration``; then one JSON line::

    {"path": "run.mcap", "messages": {"/amr/r1/pose": 1003, ...}, "bad": {}, "duration": 10.0}

``OUT`` ending in ``.mcap`` is a single MCAP file; any other name a rosbag2 bag directory.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import sys
import time
from collections import Counter
from typing import Any

from amrbridge.cli.common import positive_float, print_json
from amrbridge.cli.zenoh_client import Declared, add_session_arguments, open_client, prefix_of, run, stop_on_signals

TOPICS = ("pose", "odom", "wheels", "status", "cmd_vel", "estop")
CONFIG_QUERY_TIMEOUT = 2.0  # s


def topics(text: str) -> tuple[str, ...]:
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [t for t in names if t not in TOPICS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown topic {bad[0] if bad else '(none)'!r} (choose from "
                                         f"{', '.join(TOPICS)})")
    return names


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", metavar="OUT", help="OUT.mcap: one MCAP file; any other name: a rosbag2 bag directory")
    add_session_arguments(p)
    p.add_argument("--topics", type=topics, default=TOPICS, metavar="T,…",
                   help=f"what to record (default all: {','.join(TOPICS)})")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S", help="stop after S seconds")


def main(args: argparse.Namespace) -> int:
    from amrbridge.bag import BagWriter

    writer = BagWriter(args.out)  # refuses an existing path before anything connects
    return run(_record(args, writer))


class Recorder:
    """Zenoh samples → bag messages (on the loop). ``frame_id`` stamps the PoseStamped messages."""

    def __init__(self, writer: Any, prefix: str, frame_id: str = "odom") -> None:
        from amrbridge import bag

        self.writer, self.prefix, self.frame_id = writer, prefix, frame_id
        self.bad: Counter[str] = Counter()
        self._topic = {name: bag.topic_name(f"{prefix}/{name}") for name in TOPICS}
        self._bag = bag

    def on_sample(self, name: str, data: bytes, encoding: str, delete: bool, t_ns: int) -> None:
        from amrbridge.errors import ProtocolError

        if delete:
            return
        try:
            msgtype, payload = self.convert(name, data, encoding)
        except ProtocolError:
            self.bad[self._topic[name]] += 1
            return
        self.writer.write(self._topic[name], msgtype, t_ns, payload)

    def convert(self, name: str, data: bytes, encoding: str) -> tuple[str, bytes]:
        """(ROS 2 message type, CDR) of one sample; ProtocolError when it does not decode."""
        from amrbridge import messages
        from amrbridge.errors import ProtocolError

        bag = self._bag
        if name == "cmd_vel":
            cmd = messages.decode_cmd_vel(data, encoding)  # the bridge's own rule: PayloadError if it refuses
            return bag.TWIST, messages.encode_twist_cdr(cmd.vx, cmd.vy, cmd.wz)
        if name == "odom":
            bag.check_cdr(data, bag.ODOMETRY)
            return bag.ODOMETRY, bytes(data)
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            if name != "estop":
                raise ProtocolError(f"{name}: not UTF-8") from None
            text = data.hex()  # an e-stop is an e-stop whatever it carries: keep it visible
        if name == "pose":
            try:
                p = json.loads(text)
                return bag.POSE_STAMPED, bag.pose_stamped_cdr(float(p["stamp"]), float(p["x"]), float(p["y"]),
                                                              float(p["theta"]), self.frame_id)
            except (ValueError, TypeError, KeyError) as exc:
                raise ProtocolError(f"pose: {exc}") from None
        return bag.STRING, bag.string_cdr(text)


async def _record(args: argparse.Namespace, writer: Any) -> int:
    loop = asyncio.get_running_loop()
    prefix = prefix_of(args)
    stop = asyncio.Event()
    start = time.monotonic()
    with stop_on_signals(loop, stop):
        out = Declared(await asyncio.to_thread(open_client, args))
        try:
            rec = Recorder(writer, prefix, await _frame_id(out.session, prefix))
            with writer:
                for name in args.topics:
                    out.keep(out.session.declare_subscriber(f"{prefix}/{name}", _callback(loop, rec, name)))
                print(f"record: {prefix}/{{{','.join(args.topics)}}} → {args.out} (Ctrl-C to stop)",
                      file=sys.stderr, flush=True)
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), args.duration)
                out.close()
                await asyncio.sleep(0)  # samples already handed to the loop are written, not lost
        finally:
            out.close()
    print_json({"path": args.out, "messages": dict(sorted(writer.counts.items())), "bad": dict(sorted(rec.bad.items())),
                "duration": round(time.monotonic() - start, 3)})
    return 0


def _callback(loop: asyncio.AbstractEventLoop, rec: Recorder, name: str):
    """Zenoh thread: copy the sample and its receive time, hand it to the loop, nothing else."""
    import zenoh

    def cb(sample: Any) -> None:
        args = (name, sample.payload.to_bytes(), str(sample.encoding), sample.kind == zenoh.SampleKind.DELETE,
                time.time_ns())
        with contextlib.suppress(RuntimeError):  # the loop is closing
            loop.call_soon_threadsafe(rec.on_sample, *args)

    return cb


async def _frame_id(session: Any, prefix: str) -> str:
    """The bridge's odometry frame (``control.frame_id`` of ``…/config``), ``odom`` if it does not answer."""
    def query() -> str:
        try:
            for reply in session.get(f"{prefix}/config", timeout=CONFIG_QUERY_TIMEOUT):
                if reply.ok is not None:
                    frame = json.loads(reply.ok.payload.to_bytes()).get("control", {}).get("frame_id")
                    if isinstance(frame, str) and frame:
                        return frame
        except Exception:  # noqa: BLE001 - no bridge, no answer, not JSON: the default frame
            pass
        return "odom"

    return await asyncio.to_thread(query)

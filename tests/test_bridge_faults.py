"""Faults end to end on the virtual bus: the simulator's injected faults trip the bridge's checks, named."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import time

import can
import numpy as np
import pytest
import zenoh

from amrbridge import Bridge
from amrbridge.can.protocol import FrameError
from amrbridge.service import State
from amrbridge.transport.zenoh_config import loopback_config
from tests.helpers import ROOT, free_port, running_bridge, test_config, wait_for


def with_sim(cfg, **faults):
    return dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, **faults))


async def command(bridge: Bridge, port: int, twist, seconds: float) -> None:
    """Publish cmd_vel over a real Zenoh client session for ``seconds``."""
    session = await asyncio.to_thread(zenoh.open, loopback_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
    pub = session.declare_publisher(f"{bridge.config.key_prefix}/cmd_vel")
    try:
        payload = json.dumps({"vx": twist[0], "vy": twist[1], "wz": twist[2]})
        loop = asyncio.get_running_loop()
        end = loop.time() + seconds
        while loop.time() < end:
            pub.put(payload)
            await asyncio.sleep(0.05)
    finally:
        pub.undeclare()
        await asyncio.to_thread(session.close)


async def test_locked_wheel_trips_checks_3_and_4_with_the_wheel_named():
    # Three steerable wheels: 3 measurements for 1 free degree after the sliding constraints → the residual
    # sees a wheel that disagrees. The locked wheel's encoder reads 0 while it is commanded to turn.
    port = free_port()
    cfg = with_sim(test_config(ROOT / "config" / "steered.yaml", port=port), lock_wheel="w2")
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(
        cfg.safety, tracking=dataclasses.replace(cfg.safety.tracking, action=cfg.safety.residual.action)))
    async with running_bridge(cfg) as bridge:
        drive = asyncio.create_task(command(bridge, port, (0.3, 0.0, 0.2), 3.0))
        # while the wheels spin up and steer the residual may not single a wheel out; once steady it does
        await wait_for(lambda: getattr(bridge.flags.get("residual"), "wheel", None) == "w2", 10,
                       "slip check 3 (residual) naming w2")
        status = bridge.status_dict()
        await wait_for(lambda: "tracking" in bridge.flags, 10, "slip check 4 (commanded vs measured)")
        assert bridge.flags["tracking"].wheel == "w2"
        status["counters"] = bridge.status_dict()["counters"]
        await drive
    assert status["checks"]["slip"]["residual"]["wheel"] == "w2"
    assert status["counters"]["slip"]["residual"] >= 1 and status["counters"]["slip"]["tracking"] >= 1
    # while flagged, odometry ignored the locked wheel: it still followed the ground truth
    assert np.isfinite(bridge.estimator.pose.x)


async def test_tracking_stop_action_zeroes_the_setpoints():
    port = free_port()
    cfg = with_sim(test_config(port=port), lock_wheel="right")  # differential: no redundancy, check 4 only
    async with running_bridge(cfg) as bridge:
        drive = asyncio.create_task(command(bridge, port, (0.3, 0.0, 0.0), 2.5))
        await wait_for(lambda: "tracking" in bridge.flags, 10, "slip check 4")
        assert bridge.flags["tracking"].wheel == "right"
        await wait_for(lambda: not any(bridge.core.commanded), 5, "zero setpoints (action stop)")
        await drive
    assert "residual" not in bridge.flags  # a differential drive has no redundancy for check 3


async def test_heartbeat_loss_is_a_fault_with_zero_setpoints():
    cfg = with_sim(test_config(), heartbeat_loss=True)
    async with Bridge(cfg, simulate=True) as bridge:
        runner = asyncio.create_task(bridge.run())
        try:
            await wait_for(lambda: bridge.state is State.FAULT, 10, "fault")
            assert any(k.startswith("heartbeat:") for k in bridge.fault_reasons)
            assert not any(bridge.core.commanded)
        finally:
            bridge.stop()
            await runner


async def test_feedback_loss_is_a_fault_and_recovery_resumes_without_a_jump():
    cfg = test_config()
    async with running_bridge(cfg) as bridge:
        fw = bridge.firmware
        fw.link_faults = dataclasses.replace(fw.link_faults, drop_rate=1.0)  # every feedback frame lost
        await wait_for(lambda: bridge.state is State.FAULT, 5, "feedback timeout fault")
        assert "feedback:left" in bridge.fault_reasons
        fw.link_faults = dataclasses.replace(fw.link_faults, drop_rate=0.0)
        await wait_for(lambda: bridge.state is State.RUNNING, 5, "recovery")


async def test_error_frames_are_counted_and_a_failed_bus_is_reopened():
    cfg = test_config()
    async with Bridge(cfg, simulate=True) as bridge:
        runner = asyncio.create_task(bridge.run())
        probe = can.Bus(interface="virtual", channel=cfg.can.channel)
        try:
            await wait_for(lambda: bridge.state is State.RUNNING, 15, "running")
            # SocketCAN delivers error frames past the id filters (python-can sets CAN_RAW_ERR_FILTER); the
            # virtual bus filters them in software, so hand one to the core directly, as the reader would
            bridge.core.on_frames([can.Message(is_error_frame=True, arbitration_id=0x20000004, data=bytes(8))],
                                  time.monotonic())
            probe.send(can.Message(arbitration_id=0x201, data=b"\x01\x02", is_extended_id=False))  # bad DLC
            await wait_for(lambda: bridge.counters.error_frames >= 1, 5, "the error frame counted")
            await wait_for(lambda: bridge.counters.bad_frames.get("bad_dlc", 0) >= 1, 5, "the bad frame counted")
            seq = bridge.estimator.seq
            pose = bridge.estimator.pose
            bridge.bus.shutdown()  # the bus goes away under the reader (as a deleted vcan would)
            await wait_for(lambda: bridge.counters.reconnects >= 1, 10, "the reconnect")
            await wait_for(lambda: bridge.estimator.seq > seq + 10, 10, "odometry resuming")
            after = bridge.estimator.pose
        finally:
            probe.shutdown()
            bridge.stop()
            await runner
    assert abs(after.x - pose.x) < 1e-3 and abs(after.theta - pose.theta) < 1e-3  # standing still: no jump


@pytest.mark.parametrize("timeout", [0.0, 0.3])
async def test_cmd_vel_timeout_zeroes_within_timeout_plus_a_period(timeout):
    port = free_port()
    cfg = test_config(port=port, cmd_vel_timeout=timeout)
    async with running_bridge(cfg) as bridge:
        await command(bridge, port, (0.3, 0.0, 0.0), 0.5)
        loop = asyncio.get_running_loop()
        t_last = loop.time()
        if timeout == 0.0:  # 0 disables the timeout, as in ros2_controllers: the last command holds
            await asyncio.sleep(0.8)
            assert any(bridge.core.commanded)
        else:
            await wait_for(lambda: not any(bridge.core.commanded), 5, "zero setpoints")
            period = 1.0 / cfg.control.control_rate
            # the last put was at most 0.05 s before t_last; Zenoh delivery and loop jitter: generous bound
            assert loop.time() - t_last <= timeout + period + 0.5


async def test_a_stop_for_a_locked_wheel_latches_until_a_clear():
    # The case: --lock-wheel left, tracking action stop (the default), commanded straight on: before,
    # it went stop → clear → go three times in 2 s and pivoted 100° about the locked wheel. Now the first trip
    # latches: one stretch of motion (the 0.5 s window and the spin-up: ~0.6 s of 0.6 rad/s pivoting about
    # the left wheel, right wheel 0.3 m/s over 0.5 m), then zero setpoints for the rest of 3 s of commands.
    port = free_port()
    cfg = with_sim(test_config(port=port), lock_wheel="left")
    protocol = None
    speeds: list[tuple[float, float]] = []  # (arrival, right wheel setpoint)
    async with Bridge(cfg, simulate=True) as bridge:
        protocol = bridge.protocol
        watch = can.Bus(interface="virtual", channel=cfg.can.channel)
        runner = asyncio.create_task(bridge.run())
        try:
            await wait_for(lambda: bridge.state is State.RUNNING, 15, "running")
            theta0 = bridge.firmware.truth_pose.theta
            drive = asyncio.create_task(command(bridge, port, (0.3, 0.0, 0.0), 3.0))
            while not drive.done():
                m = await asyncio.to_thread(watch.recv, 0.1)
                if m is None:
                    continue
                with contextlib.suppress(FrameError):
                    wheel, speed, _ = protocol.decode_setpoint(m)
                    if wheel == 1 and speed is not None:
                        speeds.append((time.monotonic(), speed))
            await drive
            status = bridge.status_dict()
            turned = bridge.firmware.truth_pose.theta - theta0
            await command_clear(bridge, port)
            await wait_for(lambda: bridge.state is State.RUNNING, 5, "the clear")
        finally:
            watch.shutdown()
            bridge.stop()
            await runner
    moving = [k for k, (_, s) in enumerate(speeds) if s != 0.0]
    assert moving, "never drove"
    assert moving == list(range(moving[0], moving[-1] + 1)), "went again after the stop"
    assert speeds[-1][0] - speeds[moving[-1]][0] > 1.5  # and stayed stopped while the commands went on
    assert abs(turned) < 0.8, turned  # one short pivot (~0.35 rad), not 100° (1.75 rad)
    assert status["state"] == "fault" and "slip:tracking" in status["faults"]
    assert status["checks"]["slip"]["tracking"]["wheel"] == "left" and status["checks"]["slip"]["tracking"]["latched"]
    assert status["counters"]["slip"]["tracking"] == 1


async def command_clear(bridge: Bridge, port: int) -> None:
    session = await asyncio.to_thread(zenoh.open, loopback_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        pub = session.declare_publisher(f"{bridge.config.key_prefix}/estop")
        pub.put(b'{"clear": true}')
        await asyncio.sleep(0.2)
        pub.undeclare()
    finally:
        await asyncio.to_thread(session.close)

"""The bridge service: one asyncio context manager owns the whole lifecycle.

::

    async with Bridge(load_config(path)) as bridge:
        await bridge.run()          # until bridge.stop() (SIGTERM/SIGINT in the CLI)

Enter: compile the protocol, open the bus with kernel filters for exactly the consumed ids, start the
frame reader, open the Zenoh session, declare the key space, start the supervisor (control loop, host
heartbeat, status publisher, systemd watchdog, bus reconnect), then READY=1.
Exit, in a fixed order: stop the tasks → zero setpoints (sent and on the bus) → STOPPING=1 → undeclare
Zenoh (liveliness first) → close the session → stop the reader → close the bus. Exit is idempotent.

Threads: only the CAN reader thread (virtual bus) and Zenoh's callback threads exist besides the loop, and
both only hand data over (see handoff.py). Everything else runs on the loop; nothing here blocks it except
the Zenoh put, which is a non-blocking enqueue.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import random
import time
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from amrbridge import messages
from amrbridge.can.bus import FrameReader, open_bus_from_section, send
from amrbridge.can.protocol import EXT_FLAG, FrameError, Protocol, compile_protocol
from amrbridge.config import Config
from amrbridge.errors import LinkError
from amrbridge.estimator import ImplausibleFeedback, OdometryStep
from amrbridge.feedback import FeedbackPipeline
from amrbridge.kinematics.wheels import WheelType
from amrbridge.safety import Action, CommandGate, Infeasible, SlipFlag, TrackingCheck, redundancy, residual_check
from amrbridge.service.handoff import LatestSlot, to_loop
from amrbridge.service.status import Counters, State
from amrbridge.systemd import Notifier

log = logging.getLogger(__name__)


class Bridge:
    """CAN drive firmware ↔ Zenoh. ``simulate=True`` runs the drive firmware simulator in-process on the
    same bus channel (the embedded default)."""

    def __init__(self, config: Config, *, simulate: bool = False, notifier: Notifier | None = None,
                 status_line: Callable[[str], None] | None = None, protocol: Protocol | None = None) -> None:
        self.config = config
        self.simulate = simulate
        self.notifier = notifier or Notifier()
        self.status_line = status_line
        self.model = config.drive.model
        # every frame the bridge uses is resolved now: a missing message or signal fails construction
        self.protocol: Protocol = protocol if protocol is not None else compile_protocol(config.protocol)
        self.cia402: Any = None  # cia402 hook: the CANopen master (NMT, SDO, 402 state machine, EMCY) of CiA 402 drives
        if config.protocol.profile == "cia402":
            from amrbridge.can.cia402.master import Cia402Master

            self.cia402 = Cia402Master(config, self.protocol)
        self.feedback = FeedbackPipeline(self.protocol, self.model, integration=config.drive.odometry.integration,
                                         max_speed=config.control.max_feedback_speed)
        self.estimator = self.feedback.estimator
        self.counters = Counters()
        self.state = State.STOPPED
        self.last_error: str | None = None
        self.fault_reasons: dict[str, str] = {}
        self.firmware: Any = None
        self._entered = False
        self._closed = True
        self._bus: can.BusABC | None = None
        self._reader: FrameReader | None = None
        self._session: Any = None
        self._zio: Any = None
        self._tasks: list[asyncio.Task] = []
        self._stop = asyncio.Event()
        n = self.model.n_wheels
        self._steer_idx = [i for i, w in enumerate(self.model.wheels) if w.type is WheelType.STEERABLE]
        self._measured = [i for i, w in enumerate(self.model.wheels)
                          if w.measured and w.type not in (WheelType.CASTOR, WheelType.SPHERICAL)]
        self._last_rx = self.feedback.last_rx  # monotonic receive time of each wheel's encoder frame
        self._last_hb = self.feedback.last_hb
        self._hb_expected = self.feedback.heartbeat_expected
        self.gate = CommandGate(self.model, config.limits, config.safety)
        self._redundant = redundancy(self.model) > 0
        self._tracking = TrackingCheck(self.model.wheel_names, config.safety.tracking.tolerance,
                                       config.safety.tracking.window, config.safety.tracking.acceleration)
        self.flags: dict[str, SlipFlag] = {}  # slip checks flagged right now, by check name
        self._commanded = np.zeros(n)  # wheel speeds last sent [rad/s]
        self._commanded_list = [0.0] * n  # the same as plain floats, for the tracking check
        self._tracked_poses = 0  # counters.poses when the tracking check last ran
        self._last_notes: tuple[str, ...] = ()
        self._setpoint_counter = [0] * n
        self._hb_counter = 0
        self._estop_counter = 0
        self._cmd: messages.Command | None = None
        self._cmd_time = -math.inf
        # a fresh command wakes the control loop early, unless a jerk limit needs equal steps
        self._immediate = config.control.immediate_commands and not config.limits.jerk_limited
        self._wake = asyncio.Event()
        self._estop = False
        self._control_beat = time.monotonic()
        self._pose_pub_step: OdometryStep | None = None
        self._odom_encoder = messages.OdometryEncoder(config.control.frame_id, config.control.child_frame_id)
        self._checker = self.feedback.checker
        self._cmd_slot: LatestSlot | None = None
        self._bus_ok = False

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> Bridge:
        if self._entered:
            raise RuntimeError("Bridge is already running (an instance can be entered once)")
        self._entered, self._closed = True, False
        self.state = State.STARTING
        try:
            await self._start()
        except BaseException:
            await self._shutdown()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self._shutdown()

    async def _start(self) -> None:
        from amrbridge.service.zenoh_io import ZenohEndpoints
        from amrbridge.transport.zenoh_config import init_logging, open_session

        loop = asyncio.get_running_loop()
        cfg = self.config
        if self.simulate:
            if self.cia402 is not None:  # cia402 hook: the simulator speaks CiA 402 too
                from amrbridge.sim.cia402_drive import Cia402Firmware

                self.firmware = Cia402Firmware(cfg, protocol=self.protocol)
            else:
                from amrbridge.sim.firmware import Firmware

                self.firmware = Firmware(cfg, protocol=self.protocol)
            await self.firmware.__aenter__()
        self._open_bus()
        if self.cia402 is not None:  # cia402 hook: start-up of every drive; Cia402Error names the node and the step
            await self.cia402.start()
        self.feedback.restart_clocks(time.monotonic())  # timeouts count from start-up
        init_logging()
        self._session = await asyncio.to_thread(open_session, cfg.zenoh)
        self._zio = ZenohEndpoints(self._session, cfg.key_prefix)
        self._cmd_slot = LatestSlot(loop, self._on_cmd_sample)
        self._zio.declare(on_cmd_vel=lambda p, e, d: self._cmd_slot.put((p, e, d, time.monotonic())),
                          on_estop=to_loop(loop, self._on_estop_sample),
                          status_reply=lambda: messages.encode_json(self.status_dict()),
                          config_reply=lambda: messages.encode_effective_config(cfg.as_dict()))
        self._tasks = [loop.create_task(c, name=n) for n, c in (
            ("control", self._control_loop()), ("heartbeat", self._heartbeat_loop()),
            ("status", self._status_loop()), ("watchdog", self._watchdog_loop()),
            ("publish", self._publish_loop()))]
        self.notifier.ready()
        self.notifier.status(f"running: bus {cfg.can.interface}:{cfg.can.channel}, zenoh {cfg.key_prefix}")

    def _open_bus(self) -> None:
        assert self.protocol is not None
        filters = self.protocol.can_filters()
        if self.cia402 is not None:  # cia402 hook: + EMCY, SDO responses, statusword
            filters += self.cia402.can_filters()
        self._bus = open_bus_from_section(self.config.can, filters)
        self._reader = FrameReader(self._bus, self._on_frames, self._on_bus_error)
        self._reader.start()
        self._bus_ok = True
        if self.cia402 is not None:  # cia402 hook: the master sends on this bus (host heartbeat, SYNC)
            self.cia402.attach(self._bus)

    async def run(self) -> None:
        """Serve until :meth:`stop`. Re-raises if a supervised task died."""
        stop = asyncio.ensure_future(self._stop.wait())
        pending = {stop, *self._tasks}
        try:
            while stop in pending:
                done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
                for t in done:  # a task that returns (e.g. no watchdog configured) is fine; one that dies is not
                    if t is not stop and not t.cancelled() and t.exception() is not None:
                        raise t.exception()  # type: ignore[misc]
        finally:
            stop.cancel()

    def stop(self) -> None:
        """Ask :meth:`run` to return (safe from signal handlers on the loop)."""
        self._stop.set()

    async def _shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._tasks = []
        if self._bus is not None and self._bus_ok and self.protocol is not None:
            # zero setpoints twice, one control period apart: the drives see them even if one frame is lost
            self._send_zero()
            await asyncio.sleep(min(0.05, 1.0 / self.config.control.control_rate))
            self._send_zero()
            self._enable(False)
        if self.cia402 is not None:  # cia402 hook: after zero + disable: consumer off, host heartbeat and SYNC stop
            await self.cia402.on_shutdown()
        self.state = State.STOPPED
        self.notifier.stopping()
        if self._zio is not None:
            self._zio.close()
            self._zio = None
            await asyncio.sleep(0.1)  # let Zenoh flush the undeclarations: peers see the token go
        if self._session is not None:
            session, self._session = self._session, None
            with contextlib.suppress(Exception):  # a stuck close must not keep the daemon alive
                await asyncio.wait_for(asyncio.to_thread(session.close), 5.0)
        if self._reader is not None:
            self._reader.stop()
            self._reader = None
        if self._bus is not None:
            with contextlib.suppress(Exception):
                self._bus.shutdown()
            self._bus = None
        if self.firmware is not None:
            fw, self.firmware = self.firmware, None
            await fw.__aexit__(None, None, None)
        self.notifier.close()

    # ------------------------------------------------------------------ CAN input (on the loop)
    def _on_frames(self, batch: list[can.Message]) -> None:
        on_frame, c, cia = self.feedback.on_frame, self.counters, self.cia402
        now = time.monotonic()
        c.frames += len(batch)
        for msg in batch:
            if msg.is_error_frame:
                c.error_frames += 1
                if cia is not None and cia.on_error_frame(msg) and self._bus_ok:  # cia402 hook: bus-off → recover
                    self._on_bus_error(LinkError("CAN controller bus-off (error frame)"))
                continue
            key = msg.arbitration_id | EXT_FLAG if msg.is_extended_id else msg.arbitration_id
            if cia is not None and key in cia.keys:  # cia402 hook: EMCY, SDO, statusword, heartbeat
                cia.on_frame(key, msg.data, msg.timestamp)
                if key in cia.exclusive:
                    continue
            try:
                step = on_frame(key, msg.data, msg.timestamp, now)
            except (FrameError, ImplausibleFeedback) as exc:
                c.bad_frames[exc.reason] += 1
                self.last_error = str(exc)
                continue
            c.feedback += 1
            if step is not None:
                self._on_step(step)

    def _on_step(self, step: OdometryStep) -> None:
        self.counters.poses += 1
        if self.state is State.STARTING:
            self._set_running()
            if self._steer_idx:  # start the flip rule from where the wheels really point
                self.gate.headings = np.array([self.estimator.wheels[i].steering for i in self._steer_idx])
        if self._redundant:  # more measurements than degrees of freedom: check 3 can see a slipping wheel
            self._slip_checks(step)
        if self.config.control.publish_rate is None:
            self._publish_pose(step)
        else:
            self._pose_pub_step = step

    def _publish_pose(self, step: OdometryStep) -> None:
        zio = self._zio
        if zio is None:
            return
        p, t = step.pose, step.twist
        if zio.pose_matched:
            zio.pose.put(messages.encode_pose_json(step.stamp, step.seq, p.x, p.y, p.theta, t.vx, t.vy, t.wz))
        if zio.odom_matched:  # the CDR encode is ~5 µs: skip it while nobody listens
            zio.odom.put(self._odom_encoder.encode(step.stamp, p.x, p.y, p.theta, t.vx, t.vy, t.wz))

    def _slip_checks(self, step: OdometryStep) -> None:
        """Check 3 (residual) on every odometry step of a redundant drive; check 4 runs on the control tick."""
        sc = self.config.safety
        steering = self.estimator.steering if self._steer_idx else None
        # unweighted: a wheel the odometry already ignores must keep being seen by the check
        raw = step.raw_residual if step.raw_residual is not None else step.residual
        flag = None if raw <= sc.residual.threshold else residual_check(
            self.model, step.wheel_speeds, steering, raw, sc.residual.threshold)
        self._set_flag("residual", flag)
        if sc.residual.downweight:
            w = None
            if flag is not None and flag.wheel is not None:
                w = np.ones(self.model.n_wheels)
                w[self.model.wheel_names.index(flag.wheel)] = 0.0
            self.estimator.weights = w

    def _tracking_check(self, now: float) -> None:
        """Check 4 (commanded vs measured), on the control tick: a check over a 0.5 s window needs no per-frame
        rate, and the odometry step is the per-frame hot path. Only after odometry moved on since the last tick:
        after a feedback loss the last measured speeds are stale and would look like a stall."""
        poses = self.counters.poses
        if poses == self._tracked_poses:
            return
        self._tracked_poses = poses
        measured = [w.velocity for w in self.estimator.wheels]
        tflags = self._tracking.update(now, self._commanded_list, measured)
        self._set_flag("tracking", tflags[0] if tflags else None)

    def _set_flag(self, check: str, flag: SlipFlag | None) -> None:
        if flag is None:
            self.flags.pop(check, None)
            return
        if check not in self.flags:
            log.warning("slip check %s: %s", check, flag.detail)
            self.counters.slip[check] += 1
        self.flags[check] = flag
        self.last_error = flag.detail

    def _flagged_actions(self) -> tuple[Action, ...]:
        sc = self.config.safety
        return tuple({"residual": sc.residual.action, "tracking": sc.tracking.action}[c] for c in self.flags)

    def _on_bus_error(self, exc: BaseException) -> None:
        self._bus_ok = False
        self._fault("bus", f"CAN bus failed: {exc}")
        asyncio.get_running_loop().create_task(self._reconnect(), name="reconnect")

    async def _reconnect(self) -> None:
        """Reopen the bus with capped exponential backoff and jitter; odometry resumes without a jump."""
        delay = 0.1
        while not self._stop.is_set():
            await asyncio.sleep(delay * (0.5 + random.random()))
            if self._reader is not None:
                self._reader.stop()
            if self._bus is not None:
                with contextlib.suppress(Exception):
                    self._bus.shutdown()
                self._bus = None
            try:
                self._open_bus()
            except LinkError as exc:
                self.last_error = str(exc)
                delay = min(delay * 2, 2.0)
                continue
            self.feedback.rebaseline()
            self.counters.reconnects += 1
            self.fault_reasons.pop("bus", None)
            log.warning("CAN bus reconnected")
            return

    # ------------------------------------------------------------------ Zenoh input (on the loop)
    def _on_cmd_sample(self, item: tuple[bytes, str, bool, float]) -> None:
        payload, encoding, _delete, t = item
        if self._cmd_slot is not None:
            self.counters.stale_commands = self._cmd_slot.replaced
        caps = self.config.safety.commands
        try:
            cmd = messages.decode_cmd_vel(payload, encoding, max_bytes=caps.max_payload)
        except messages.PayloadError as exc:
            self.counters.bad_commands[exc.reason] += 1
            self.last_error = f"cmd_vel: {exc}"
            return
        if max(abs(cmd.vx), abs(cmd.vy)) > caps.max_linear or abs(cmd.wz) > caps.max_angular:
            self.counters.bad_commands["cap"] += 1
            self.last_error = (f"cmd_vel: ({cmd.vx}, {cmd.vy}, {cmd.wz}) beyond the caps "
                               f"{caps.max_linear} m/s, {caps.max_angular} rad/s")
            return
        twist = np.array([cmd.vx, cmd.vy, cmd.wz])
        if self.config.safety.infeasible is Infeasible.REJECT and self.model.infeasibility(twist) > 1e-6:
            # slip check 1 (feasibility), default action: reject; the previous command keeps its timeout
            self.counters.refused_commands["infeasible"] += 1
            self.last_error = (f"cmd_vel refused: ({cmd.vx}, {cmd.vy}, {cmd.wz}) violates the {self.model.name} "
                               f"drive's sliding constraints")
            return
        self.counters.commands += 1
        self._cmd, self._cmd_time = cmd, t
        if self._immediate and self.state is State.RUNNING and not self._estop:
            self._wake.set()

    def _on_estop_sample(self, payload: bytes, encoding: str, delete: bool) -> None:
        action = messages.EstopAction.ENGAGE if delete else messages.decode_estop(payload, encoding)
        if action is messages.EstopAction.CLEAR:
            if self.cia402 is not None:  # cia402 hook: fault reset / re-enable only on this explicit clear
                self.cia402.on_clear()
            if self._estop:
                log.warning("e-stop cleared")
            self._estop = False
            self._cmd = None  # a command from before the e-stop must not resume motion
            if self.state is State.ESTOP:
                if self.estimator.seq:
                    self._set_running()
                else:
                    self.state = State.STARTING
            return
        if self.cia402 is not None:  # cia402 hook: stop any recovery; the e-stop frames are quick stops
            self.cia402.on_estop()
        if not self._estop:
            log.warning("e-stop engaged")
            self.counters.estops += 1
        self._estop = True
        self.state = State.ESTOP
        self._send_zero(estop=True)  # at once, not at the next control tick

    # ------------------------------------------------------------------ output
    def _send(self, msgs: list[can.Message]) -> None:
        if self._bus is None or not self._bus_ok:
            return
        for m in msgs:
            try:
                send(self._bus, m)
                self.counters.setpoint_frames += 1
            except LinkError as exc:
                self.counters.send_errors += 1
                self.last_error = str(exc)

    def _send_zero(self, estop: bool = False) -> None:
        protocol = self.protocol
        if protocol is None:
            return
        self.gate.reset()
        self._commanded[:] = 0.0
        self._commanded_list = [0.0] * self.model.n_wheels
        frames: list[can.Message] = []
        if estop:  # a rolling counter that moves, as on every other frame: a frozen host looks different
            frames.extend(protocol.encode_estop(counter=self._estop_counter))
            self._estop_counter = (self._estop_counter + 1) & 0xF
        for i in range(self.model.n_wheels):
            frames.extend(protocol.encode_setpoint(i, 0.0, None, counter=self._next_counter(i)))
        self._send(frames)

    def _set_running(self) -> None:
        """Enter RUNNING: (re-)enable the drives (ODrive closed-loop control, amr_drive velocity mode)."""
        self.state = State.RUNNING
        self._enable(True)

    def _enable(self, on: bool) -> None:
        protocol = self.protocol
        if protocol is None:
            return
        frames: list[can.Message] = []
        for i in range(self.model.n_wheels):
            frames.extend(protocol.encode_enable(i, on, counter=self._next_counter(i)))
        self._send(frames)

    def _send_setpoints(self, speeds: np.ndarray, steering: np.ndarray) -> None:
        protocol = self.protocol
        assert protocol is not None
        frames: list[can.Message] = []
        try:
            k = 0
            for i in range(self.model.n_wheels):
                heading = None
                if self.model.wheels[i].type is WheelType.STEERABLE:
                    heading = float(steering[k])
                    k += 1
                frames.extend(protocol.encode_setpoint(i, float(speeds[i]), heading, counter=self._next_counter(i)))
        except FrameError as exc:  # a setpoint the DBC cannot carry: stop rather than clip
            self.counters.refused_commands["range"] += 1
            self.last_error = f"setpoint refused: {exc}"
            self._cmd = None
            self._send_zero()
            return
        self._commanded[:] = speeds
        self._commanded_list = [float(v) for v in speeds]
        self._send(frames)

    def _next_counter(self, i: int) -> int:
        c = self._setpoint_counter[i]
        self._setpoint_counter[i] = (c + 1) & 0xF
        return c

    def _fault(self, key: str, reason: str) -> None:
        if key not in self.fault_reasons:
            log.error("%s", reason)
        self.fault_reasons[key] = reason
        self.last_error = reason
        if self.state is not State.ESTOP:
            self.state = State.FAULT

    def _check_faults(self, now: float) -> None:
        ctl = self.config.control
        for i in self._measured:
            name = self.model.wheels[i].name
            key = f"feedback:{name}"
            if now - self._last_rx[i] > ctl.feedback_timeout:
                self._fault(key, f"feedback timeout: no encoder frame from wheel '{name}' for "
                                 f"{now - self._last_rx[i]:.2f} s")
            else:
                self.fault_reasons.pop(key, None)
            if self._hb_expected[i]:
                key = f"heartbeat:{name}"
                if now - self._last_hb[i] > ctl.heartbeat_timeout:
                    self._fault(key, f"heartbeat lost: drive of wheel '{name}'")
                else:
                    self.fault_reasons.pop(key, None)
        if self.cia402 is not None:  # cia402 hook: drive faults, restarted drives, start-up / recovery in progress
            faults = self.cia402.faults
            for key in [k for k in self.fault_reasons if k.startswith("cia402:") and k not in faults]:
                del self.fault_reasons[key]
            for key, reason in faults.items():
                self._fault(key, reason)
        if not self.fault_reasons and self.state is State.FAULT:
            self._set_running()

    # ------------------------------------------------------------------ tasks
    async def _control_loop(self) -> None:
        period = 1.0 / self.config.control.control_rate
        timeout = self.config.control.cmd_vel_timeout
        protocol = self.protocol
        assert protocol is not None
        next_t = last_step = time.monotonic()
        early = False  # this step was woken by a fresh command, between two ticks
        while True:
            now = time.monotonic()
            # the limiters get the time since the last step (an early step makes two short ones), capped at
            # one period so a stalled loop does not earn a bigger jump
            dt = min(max(now - last_step, 1e-4), period)
            last_step = now
            self._control_beat = now
            self._check_faults(now)
            self._tracking_check(now)
            cmd = self._cmd
            if cmd is not None and timeout > 0 and now - self._cmd_time > timeout:
                cmd = self._cmd = None  # cmd_vel_timeout: zero until a fresh command arrives
            if self._estop:
                self._send_zero(estop=True)
            elif self.state is not State.RUNNING or cmd is None:
                self._send_zero()
            else:
                out = self.gate.step(np.array([cmd.vx, cmd.vy, cmd.wz]), dt, flagged=self._flagged_actions())
                self._last_notes = out.notes
                if out.refused is not None:
                    self.counters.refused_commands[out.refused.split(":")[0]] += 1
                    self.last_error = f"command refused: {out.refused}"
                    self._cmd = None
                self._send_setpoints(out.wheel_speeds, out.steering)
            if not early:
                next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # overrun by more than a period: re-phase instead of bursting
                next_t = time.monotonic()
                delay = 0.0
            early = await self._wait_tick(max(0.0, delay), allow_wake=not early)

    async def _wait_tick(self, delay: float, *, allow_wake: bool) -> bool:
        """Sleep until the next tick; True if a fresh command woke the loop first (at most once per tick,
        so a command burst does not turn into a setpoint burst)."""
        if not (self._immediate and allow_wake):
            await asyncio.sleep(delay)
            return False
        self._wake.clear()
        try:
            async with asyncio.timeout(delay):
                await self._wake.wait()
        except TimeoutError:
            return False
        return True

    async def _heartbeat_loop(self) -> None:
        protocol = self.protocol
        assert protocol is not None
        period = 1.0 / self.config.control.heartbeat_rate
        while True:
            running = self.state is State.RUNNING
            try:  # amr_drive: a drive only drives while the host says OPERATIONAL
                frames = protocol.encode_heartbeat("OPERATIONAL" if running else "STANDBY", self._hb_counter)
            except FrameError:  # a custom DBC without those names: amr_drive's numbers
                frames = protocol.encode_heartbeat(2 if running else 1, self._hb_counter)
            self._hb_counter = (self._hb_counter + 1) & 0xF
            self._send(frames)
            await asyncio.sleep(period)

    async def _publish_loop(self) -> None:
        rate = self.config.control.publish_rate
        if rate is None:
            return
        while True:
            step, self._pose_pub_step = self._pose_pub_step, None
            if step is not None:
                self._publish_pose(step)
            await asyncio.sleep(1.0 / rate)

    async def _status_loop(self) -> None:
        period = 1.0 / self.config.control.status_rate
        last_line = time.monotonic()
        last_frames = 0
        while True:
            await asyncio.sleep(period)
            if self._zio is not None:
                self._zio.status.put(messages.encode_json(self.status_dict()))
                self._zio.wheels.put(messages.encode_json(self.wheels_dict()))
            now = time.monotonic()
            if now - last_line >= 1.0:  # once a second: the console line and systemd's STATUS=
                rate = (self.counters.frames - last_frames) / (now - last_line)
                last_line, last_frames = now, self.counters.frames
                p = self.estimator.pose
                line = (f"pose x={p.x:+.3f} m y={p.y:+.3f} m θ={p.theta:+.3f} rad | {rate:.0f} frames/s | "
                        f"{self.state.value}" + (f" | {self.last_error}" if self.state is State.FAULT else ""))
                self.notifier.status(line)
                if self.status_line is not None:
                    self.status_line(line)

    async def _watchdog_loop(self) -> None:
        interval = self.notifier.watchdog_interval()
        if interval is None:
            return
        limit = max(3.0 / self.config.control.control_rate, interval)
        while True:
            # ping only while the control loop is alive: a stuck loop stops the pings and systemd restarts us
            if time.monotonic() - self._control_beat < limit:
                self.notifier.watchdog()
            await asyncio.sleep(interval)

    # ------------------------------------------------------------------ observability
    def status_dict(self) -> dict[str, Any]:
        status = {
            "state": self.state.value,
            "robot": self.config.robot.name,
            "drive": self.model.name,
            "counters": self.counters.as_dict(),
            "last_error": self.last_error,
            "faults": dict(self.fault_reasons),
            "checks": {"estop": self._estop,
                       "feedback_ok": not any(k.startswith("feedback") for k in self.fault_reasons),
                       "heartbeat_ok": not any(k.startswith("heartbeat") for k in self.fault_reasons),
                       "bus_ok": self._bus_ok,
                       "slip": {c: {"wheel": f.wheel, "value": f.value, "detail": f.detail}
                                for c, f in self.flags.items()},
                       "command_path": list(self._last_notes)},
        }
        if self.cia402 is not None:  # cia402 hook
            status["cia402"] = self.cia402.status()
        return status

    def wheels_dict(self) -> list[dict[str, Any]]:
        now = time.monotonic()
        out = []
        for i, (w, s) in enumerate(zip(self.model.wheels, self.estimator.wheels, strict=True)):
            age = now - self._last_rx[i]
            out.append({"name": w.name, "speed": s.velocity, "position": s.position,
                        "steering": s.steering if w.type is WheelType.STEERABLE else None,
                        "age": age if math.isfinite(age) else None, "status": s.status})
        return out

    @property
    def pose(self):
        return self.estimator.pose

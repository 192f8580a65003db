"""The drive firmware simulator over python-can's virtual bus, with the test acting as the bridge (plain
``Protocol.encode_*`` / ``decode_message``). Every test has its own channel; waits are events with bounds."""

import asyncio
import dataclasses
import functools
import json
import math
import statistics
import threading
import time
import uuid
from pathlib import Path

import can
import pytest
from can.interfaces import virtual

from amrbridge.can.bus import FrameReader
from amrbridge.can.protocol import CounterChecker, Feedback, FeedbackKind, FrameError, compile_protocol
from amrbridge.cli import main as cli_main
from amrbridge.config import load_config
from amrbridge.errors import ConfigError
from amrbridge.sim import DriveState, Firmware, run_firmware

CONFIG = Path(__file__).resolve().parents[1] / "config"
FAST = {"time_constant": 0.01, "max_acceleration": 1000.0, "max_steering_rate": 50.0, "heartbeat_period": 0.02}


def channel() -> str:
    return f"sim-{uuid.uuid4().hex[:10]}"


def robot(name: str, **sim):
    """A robot config with quick wheels (so waits are short) and ``sim`` overrides."""
    cfg = load_config(CONFIG / f"{name}.yaml")
    return dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, **(FAST | sim)))


#: compiling the 256-controller VESC DBC takes a while; a Protocol is immutable, so share it
protocol_of = functools.lru_cache(compile_protocol)


def readers() -> int:
    return sum(t.name == "can-reader" for t in threading.enumerate())


@pytest.fixture(autouse=True)
def no_leaks():
    before = readers()
    yield
    assert readers() == before, "a FrameReader thread outlived its test"
    assert not any(name.startswith("sim-") for name in virtual.channels), "a virtual bus was not shut down"


class Host:
    """The bridge's side of the bus: sends setpoints / heartbeats, decodes every frame the drives send."""

    def __init__(self, protocol, ch: str) -> None:
        self.p = protocol
        self.bus = can.Bus(interface="virtual", channel=ch, can_filters=protocol.can_filters())
        self.rx: list[tuple[float, can.Message, Feedback | FrameError]] = []  # (arrival time.time(), frame, decoded)
        self.changed = asyncio.Event()
        self.counters = [0] * len(protocol.wheels)
        self.hb_counter = 0
        self.speeds: list[float] = [0.0] * len(protocol.wheels)
        self.headings: list[float] | None = None
        self.heartbeat = True
        self.estop: list[can.Message] = []  # sent every tick while non-empty, as the bridge does
        self._reader = FrameReader(self.bus, self._on_frames)
        self._reader.start()
        self._task: asyncio.Task | None = None

    def _on_frames(self, batch: list[can.Message]) -> None:
        now = time.time()
        for m in batch:
            try:
                fb: Feedback | FrameError = self.p.decode_message(m)
            except FrameError as exc:
                fb = exc
            self.rx.append((now, m, fb))
        self.changed.set()

    async def until(self, predicate, timeout: float = 15.0) -> None:
        async with asyncio.timeout(timeout):
            while not predicate():
                self.changed.clear()
                await self.changed.wait()

    def send(self, frames) -> None:
        for m in frames:
            self.bus.send(m)

    def setpoints(self) -> None:
        for i, speed in enumerate(self.speeds):
            heading = None if self.headings is None or self.headings[i] is None else self.headings[i]
            self.send(self.p.encode_setpoint(i, speed, heading, counter=self.counters[i]))
            self.counters[i] += 1

    def drive(self, speeds, headings=None, period: float = 0.01) -> None:
        """Keep sending setpoints every ``period`` (+ an OPERATIONAL host heartbeat every 5th)."""
        self.speeds, self.headings = list(speeds), headings

        async def loop():
            k = 0
            while True:
                self.send(self.estop)
                self.setpoints()
                if self.heartbeat and k % 5 == 0:
                    self.send(self.p.encode_heartbeat("OPERATIONAL", self.hb_counter))
                    self.hb_counter += 1
                k += 1
                await asyncio.sleep(period)

        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(loop())

    def feedback(self, kind: FeedbackKind | None = None, wheel: int | None = None) -> list[Feedback]:
        return [fb for _, _, fb in self.rx if isinstance(fb, Feedback) and (kind is None or fb.kind is kind)
                and (wheel is None or fb.wheel == wheel)]

    def last(self, kind: FeedbackKind, wheel: int) -> Feedback | None:
        for _, _, fb in reversed(self.rx):
            if isinstance(fb, Feedback) and fb.kind is kind and fb.wheel == wheel:
                return fb
        return None

    def speed_is(self, wheel: int, speed: float, tol: float) -> bool:
        """The wheel's last reported velocity is ``speed`` ± ``tol`` (VESC: STATUS, not STATUS_5)."""
        for _, _, fb in reversed(self.rx):
            if isinstance(fb, Feedback) and fb.wheel == wheel and fb.velocity_rad_s is not None:
                return abs(fb.velocity_rad_s - speed) <= tol
        return False

    async def close(self) -> None:
        if self._task is not None:
            task, self._task = self._task, None
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
        await asyncio.to_thread(self._reader.stop)
        self.bus.shutdown()  # python-can: a second shutdown is a no-op


@pytest.fixture
async def bench():
    """``await bench(cfg, **firmware_kwargs)`` → (firmware, host) on a fresh channel, both closed afterwards.

    The setpoint watchdog is 0.5 s here: this VM's event loop stalls up to ~0.1 s now and then, and a
    stop of real firmware's 50 ms watchdog is not what these tests look at (test_watchdog_defaults is)."""
    opened = []

    async def make(cfg, **kwargs):
        ch = channel()
        protocol = protocol_of(cfg.protocol)
        host = Host(protocol, ch)
        fw = Firmware(cfg, channel=ch, protocol=protocol, **({"watchdog": 0.5} | kwargs))
        opened.append((fw, host))
        await fw.start()
        return fw, host

    yield make
    for fw, host in opened:
        await asyncio.gather(host.close(), fw.stop())


async def eventually(predicate, timeout: float = 15.0) -> None:
    """For state the firmware keeps (its counters): check every few ms, within a bound."""
    async with asyncio.timeout(timeout):
        while not predicate():
            await asyncio.sleep(0.005)


# ---------------------------------------------------------------------------------------------- amr_drive
async def test_amr_drive_feedback_converges_with_valid_counters_and_crc(bench):
    fw, host = await bench(robot("differential"))
    host.drive([4.0, 3.0])
    await host.until(lambda: host.speed_is(0, 4.0, 0.02) and host.speed_is(1, 3.0, 0.02)
                     and len(host.feedback(FeedbackKind.ENCODER, 0)) >= 20)
    errors = [fb for _, _, fb in host.rx if isinstance(fb, FrameError)]
    assert not errors  # every DLC, CRC and range checked by the bridge's own decoder
    checker = CounterChecker(host.p)
    for fb in host.feedback():
        checker.check(fb)  # rolling counters continuous on every frame id, no skips
    times = [t for t, m, fb in host.rx if isinstance(fb, Feedback) and fb.kind is FeedbackKind.ENCODER
             and fb.wheel == 0]
    period = statistics.median(b - a for a, b in zip(times, times[1:], strict=False))
    assert 0.5 * fw.feedback_period < period < 5 * fw.feedback_period  # about the DBC's 10 ms cycle
    hb = host.last(FeedbackKind.HEARTBEAT, 0)
    assert hb is not None and hb.state == 2 and hb.error_code == 0  # DriveState ENABLED
    assert host.last(FeedbackKind.ENCODER, 0).status & 1  # ENABLED flag
    # the robot really moved: forward, turning right (right wheel slower)
    await eventually(lambda: fw.truth_pose.x > 0.01)
    assert fw.truth_pose.theta < 0
    s = fw.stats()
    assert s.commands > 0 and not s.bad_frames and s.frames_sent > 0 and s.cycles > 0 and s.busy_s > 0


async def test_drives_wait_for_the_host(bench):
    # amr_drive: no OPERATIONAL HOST_HB → the drives stay put whatever the setpoints say
    fw, host = await bench(robot("differential"))
    host.heartbeat = False
    host.drive([4.0, 4.0])
    await host.until(lambda: len(host.feedback(FeedbackKind.HEARTBEAT, 0)) >= 3)
    assert all(fb.velocity_rad_s == 0.0 for fb in host.feedback(FeedbackKind.ENCODER))
    assert host.last(FeedbackKind.HEARTBEAT, 0).state == 1  # READY
    assert fw.plant.state(0) is DriveState.TIMEOUT


async def test_estop_latches_until_the_host_heartbeat_releases_it(bench):
    fw, host = await bench(robot("differential"))
    host.drive([4.0, 4.0])
    await host.until(lambda: host.speed_is(0, 4.0, 0.02))
    # ANY frame on 0x000 stops, even one whose CRC is wrong; the host repeats it every 10 ms while active
    host.estop = [can.Message(arbitration_id=0x000, data=b"\x00\x00\x00", is_extended_id=False)]
    await host.until(lambda: host.last(FeedbackKind.HEARTBEAT, 1).state == 4  # ESTOP
                     and host.speed_is(0, 0.0, 0.0) and host.speed_is(1, 0.0, 0.0))
    assert fw.plant.state(0) is DriveState.ESTOP  # setpoints and OPERATIONAL heartbeats kept coming
    assert fw.stats().estops > 1 and not fw.stats().bad_frames
    host.estop = []  # released by the first HOST_HB once no ESTOP frame came for 50 ms
    await host.until(lambda: host.speed_is(0, 4.0, 0.02) and host.last(FeedbackKind.HEARTBEAT, 0).state == 2)


async def test_counter_starting_near_wrap_wraps_like_the_firmware(bench):
    start = 2**31 - 300  # int32 Position, 4096 ticks per rev: wraps after 0.46 rad
    fw, host = await bench(robot("differential", counter_start=start))
    host.drive([8.0, 8.0])
    await host.until(lambda: any(fb.raw_count < 0 for fb in host.feedback(FeedbackKind.ENCODER, 0)))
    raws = [fb.raw_count for fb in host.feedback(FeedbackKind.ENCODER, 0)]
    spec = host.p.wheels[0].counter
    assert start <= raws[0] <= 2**31 - 1
    deltas = [spec.delta(a, b) for a, b in zip(raws, raws[1:], strict=False)]
    # forward and under a wheel revolution per frame (a stalled loop spaces frames out, so no tighter bound):
    # a wrong unwrap would show as a jump of about 2**32 ticks
    assert all(0 <= d < 4096 for d in deltas)
    assert sum(deltas) == raws[-1] + 2**32 - raws[0]  # wrapped once from +2^31−1 to −2^31
    travel = sum(spec.delta_rad(a, b) for a, b in zip(raws, raws[1:], strict=False))
    assert travel == pytest.approx(sum(deltas) * 2 * math.pi / 4096)


async def test_stuck_encoder_freezes_its_reading(bench):
    fw, host = await bench(robot("differential", stuck_encoder="left"))
    host.drive([4.0, 4.0])
    await host.until(lambda: host.speed_is(1, 4.0, 0.02) and len(host.feedback(FeedbackKind.ENCODER, 0)) >= 10)
    left = host.feedback(FeedbackKind.ENCODER, 0)
    assert {fb.raw_count for fb in left} == {0} and {fb.velocity_rad_s for fb in left} == {0.0}
    right = [fb.raw_count for fb in host.feedback(FeedbackKind.ENCODER, 1)]
    assert right[-1] > right[0]
    assert fw.plant.angles[0] > 0  # the wheel itself turns: the robot goes straight
    assert abs(fw.truth_pose.theta) < 1e-9


async def test_drop_rate_drops_about_that_fraction(bench):
    fw, host = await bench(robot("differential", drop_rate=0.3, seed=7, feedback_period=0.002))
    await eventually(lambda: fw.stats().frames_dropped + len(host.feedback(FeedbackKind.ENCODER)) >= 400)
    s = fw.stats()
    generated = s.frames_sent - s.heartbeats_sent + s.frames_dropped
    assert 0.2 < s.frames_dropped / generated < 0.4
    checker = CounterChecker(host.p, allowed_skips=0)
    skips = 0
    for fb in host.feedback(FeedbackKind.ENCODER):
        try:
            checker.check(fb)
        except FrameError:
            skips += 1
    assert skips > 0  # a frame lost on the wire still advanced the rolling counter


async def test_heartbeat_loss_stops_heartbeats(bench):
    fw, host = await bench(robot("differential", heartbeat_loss=True))
    await host.until(lambda: len(host.feedback(FeedbackKind.ENCODER)) >= 30)  # ≥ 0.15 s: 7 heartbeat periods
    assert host.feedback(FeedbackKind.HEARTBEAT) == []
    assert fw.stats().heartbeats_sent == 0


async def test_latency_delays_every_feedback_frame():
    cfg = robot("differential", latency=0.1)
    ch = channel()
    protocol = protocol_of(cfg.protocol)
    host = Host(protocol, ch)
    # the firmware's frames keep their sampling timestamp, so arrival − timestamp is the delay
    bus = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True,
                  can_filters=protocol.firmware_can_filters())
    try:
        async with run_firmware(cfg, bus, protocol=protocol) as fw:
            await host.until(lambda: len(host.feedback(FeedbackKind.ENCODER)) >= 10)
            delays = [t - m.timestamp for t, m, fb in host.rx if isinstance(fb, Feedback)
                      and fb.kind is FeedbackKind.ENCODER]
            assert min(delays) >= 0.1 - 0.005
            assert fw.stats().frames_sent > 0
        bus.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))  # still open: ours to close
    finally:
        await host.close()
        bus.shutdown()


async def test_bad_frames_are_counted_by_reason_and_never_crash(bench):
    fw, host = await bench(robot("differential"))
    good = host.p.encode_setpoint(0, 1.0, counter=3)[0]
    bad_crc = can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data[:-1]) + bytes([good.data[-1] ^ 1]),
                          is_extended_id=False)
    short = can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data[:4]), is_extended_id=False)
    host.send([good, good, bad_crc, short])  # the second `good` repeats counter 3: a frozen host
    await eventually(lambda: sum(fw.stats().bad_frames.values()) >= 3)
    assert dict(fw.stats().bad_frames) == {"counter": 1, "crc": 1, "bad_dlc": 1}
    assert fw.stats().commands == 1
    await host.until(lambda: len(host.feedback(FeedbackKind.ENCODER)) >= 4)  # still running
    assert fw.running


async def test_steering_feedback_follows_the_commanded_heading(bench):
    fw, host = await bench(robot("steered", max_steering_rate=5.0))
    host.drive([2.0, 2.0, 2.0], headings=[0.5, 0.5, 0.5])
    await host.until(lambda: all((fb := host.last(FeedbackKind.STEERING, i)) is not None
                                 and abs(fb.steering_rad - 0.5) < 2e-4 for i in range(3)))
    rates = [abs(fb.steering_rate_rad_s) for fb in host.feedback(FeedbackKind.STEERING)]
    assert max(rates) <= 5.0 + 1e-3
    await host.until(lambda: all(host.speed_is(i, 2.0, 0.02) for i in range(3)))
    assert not [fb for _, _, fb in host.rx if isinstance(fb, FrameError)]
    checker = CounterChecker(host.p)
    for fb in host.feedback():
        checker.check(fb)  # ENC_FB and STEER_FB each count on their own


# ---------------------------------------------------------------------------------------------- odrive, vesc
async def test_odrive_needs_closed_loop_and_estop_disarms_one_axis(bench):
    fw, host = await bench(robot("mecanum"))
    speeds = [3.0, -3.0, 3.0, -3.0]
    host.drive(speeds)
    await host.until(lambda: len(host.feedback(FeedbackKind.HEARTBEAT, 0)) >= 3)
    assert host.last(FeedbackKind.HEARTBEAT, 0).state == 1  # IDLE: the axis boots disarmed
    assert all(fb.velocity_rad_s == 0.0 for fb in host.feedback(FeedbackKind.ENCODER))
    for i in range(4):
        host.send(host.p.encode_enable(i, True))
    await host.until(lambda: all(host.speed_is(i, s, 1e-3) for i, s in enumerate(speeds)))
    assert host.last(FeedbackKind.HEARTBEAT, 2).state == 8  # CLOSED_LOOP_CONTROL
    host.send(host.p.encode_estop()[:1])  # Estop of axis 0 only
    await host.until(lambda: host.speed_is(0, 0.0, 1e-6) and (hb := host.last(FeedbackKind.HEARTBEAT, 0)).state == 1
                     and hb.error_code == 0x4000)  # IDLE, ESTOP_REQUESTED
    assert fw.plant.state(1) is DriveState.ENABLED  # the other axes drive on
    host.send(host.p.encode_enable(0, True))  # re-armed by Set_Axis_State CLOSED_LOOP_CONTROL
    await host.until(lambda: host.speed_is(0, 3.0, 1e-3) and host.last(FeedbackKind.HEARTBEAT, 0).error_code == 0)
    assert not [fb for _, _, fb in host.rx if isinstance(fb, FrameError)]


async def test_vesc_follows_set_rpm_and_coasts_on_set_current(bench):
    fw, host = await bench(robot("vesc_differential"))
    assert fw.feedback_period == 0.02  # STATUS / STATUS_5 cycle time in the DBC
    host.drive([6.0, 6.0])
    await host.until(lambda: host.speed_is(0, 6.0, 0.01) and host.speed_is(1, 6.0, 0.01))
    tach_left = [fb.raw_count for fb in host.feedback(FeedbackKind.ENCODER, 0) if fb.raw_count is not None]
    tach_right = [fb.raw_count for fb in host.feedback(FeedbackKind.ENCODER, 1) if fb.raw_count is not None]
    assert tach_left[-1] > tach_left[0] and tach_right[-1] < tach_right[0]  # the right motor is mounted inverted
    assert host.feedback(FeedbackKind.HEARTBEAT) == []  # a VESC has none
    host.send(host.p.encode_estop())  # SET_CURRENT 0 A; the host keeps sending SET_RPM, which takes over again
    await eventually(lambda: fw.stats().estops == 2)
    seen = len(host.rx)
    await host.until(lambda: len(host.rx) > seen + 8 and host.speed_is(0, 6.0, 0.01) and host.speed_is(1, 6.0, 0.01))
    assert fw.plant.state(0) is DriveState.ENABLED  # no latch in a VESC


@pytest.mark.parametrize(("name", "setpoint", "host", "period"), [
    ("differential", 0.05, 0.5, 0.01),  # amr_drive: 5 cycles of SETPOINT_n (10 ms) and of HOST_HB (100 ms)
    ("mecanum", 0.1, None, 0.01),  # odrive: the default watchdog; encoder estimates every 10 ms
    ("vesc_differential", 0.1, None, 0.02),  # vesc: STATUS every 20 ms
])
def test_watchdog_defaults(name, setpoint, host, period):
    cfg = load_config(CONFIG / f"{name}.yaml")
    protocol = protocol_of(cfg.protocol)
    fw = Firmware(cfg, protocol=protocol)
    assert fw.plant.params.setpoint_timeout == pytest.approx(setpoint)
    assert fw.plant.params.host_timeout == (None if host is None else pytest.approx(host))
    assert fw.feedback_period == pytest.approx(period) and fw.heartbeat_period == 0.1
    assert Firmware(cfg, protocol=protocol, watchdog=0.3).plant.params.setpoint_timeout == 0.3
    lenient = Firmware(cfg, protocol=protocol, require_enable=False).plant
    assert lenient.params.start_enabled and lenient.params.host_timeout is None


async def test_the_default_watchdog_stops_a_silent_host(bench):
    fw, host = await bench(robot("differential"), watchdog=None)  # amr_drive's 50 ms
    host.drive([4.0, 4.0])
    await host.until(lambda: host.speed_is(0, 4.0, 0.02))
    await host.close()  # the host falls silent
    await eventually(lambda: fw.plant.state(0) is DriveState.TIMEOUT and fw.plant.speeds[0] < 1e-3)


# ---------------------------------------------------------------------------------------------- lifecycle, CLI
async def test_teardown_is_idempotent():
    cfg = robot("differential")
    ch = channel()
    fw = Firmware(cfg, channel=ch)
    await fw.start()
    with pytest.raises(RuntimeError):
        await fw.start()
    assert fw.running
    await fw.stop()
    await fw.stop()
    assert not fw.running and ch not in virtual.channels
    await fw.wait()  # returns at once after a clean stop
    never = Firmware(cfg, channel=channel())
    await never.stop()  # never started: nothing to do


def test_fault_settings_the_robot_cannot_have_are_config_errors():
    def firmware(name, **sim):
        cfg = robot(name, **sim)
        return Firmware(cfg, protocol=protocol_of(cfg.protocol))

    with pytest.raises(ConfigError, match="sim.lock_wheel"):
        firmware("differential", lock_wheel="nope")
    with pytest.raises(ConfigError, match="sim.counter_start"):
        firmware("mecanum", counter_start=5)  # ODrive positions are float revolutions
    with pytest.raises(ConfigError, match="sim.counter_start"):
        firmware("differential", counter_start=2**31)
    with pytest.raises(ConfigError, match="sim.watchdog"):
        Firmware(robot("differential"), watchdog=math.inf)


def test_cli_runs_for_a_duration_and_prints_the_truth(capsys):
    rc = cli_main(["sim", "--config", str(CONFIG / "differential.yaml"), "--channel", channel(),
                   "--duration", "1", "--print-truth", "--slip-wheel", "left", "--slip-scale", "0.5",
                   "--drop-rate", "0.1", "--latency", "0.01", "--counter-start", "0x7ffffff0", "--heartbeat-loss"])
    out, err = capsys.readouterr()
    assert rc == 0
    truth = json.loads(out)
    assert truth["x"] == 0.0 and truth["y"] == 0.0 and truth["theta"] == 0.0  # nobody drove it
    assert truth["frames_sent"] > 0
    assert "sim:" in err


@pytest.mark.parametrize(("flags", "text"), [
    (["--lock-wheel", "nope"], "--lock-wheel: sim.lock_wheel: no wheel 'nope'"),
    (["--drop-rate", "2"], "--drop-rate: sim.drop_rate: must be within [0, 1]"),
    (["--latency", "nan"], "--latency: sim.latency: expected a number [s], got 'nan'"),
    (["--counter-start", "0x1ffffffff"], "--counter-start: sim.counter_start: "),
])
def test_cli_refuses_bad_flags_with_one_line(capsys, flags, text):
    rc = cli_main(["sim", "--config", str(CONFIG / "differential.yaml"), "--channel", channel(), *flags])
    err = capsys.readouterr().err
    assert rc == 2
    assert text in err and err.count("\n") == 1

"""The simulator and the bridge as separate processes on a real SocketCAN vcan0, checked byte by byte by
can-utils (``candump``, ``cansend``) as independent peers. Run by ``make test`` (in the qemu VM here)."""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest
import zenoh

from amrbridge.can.protocol import FeedbackKind, compile_protocol
from amrbridge.config import load_config

pytestmark = [pytest.mark.vcan, pytest.mark.timeout(400)]  # processes start slowly under TCG

ROOT = Path(__file__).resolve().parents[2]
VCAN_CFG = ROOT / "config" / "differential_vcan.yaml"
SLOW = 120  # s: python start-up with zenoh, numpy and cantools is slow under TCG emulation


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def robot_yaml(tmp_path: Path, port: int) -> Path:
    text = VCAN_CFG.read_text().replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
    path = tmp_path / "robot.yaml"
    path.write_text(text + "control: {cmd_vel_timeout: 0.3}\n")
    return path


def start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "amrbridge", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 30) -> tuple[int, str, str]:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


def wait_until(pred, timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"{proc.args!r} exited with {proc.returncode} while waiting for {what}: "
                        f"{proc.stderr.read() if proc.stderr else ''}")
        if time.monotonic() > end:
            pytest.fail(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)


def test_simulator_process_speaks_the_protocol(tmp_path, candump, can_receivers, vcan_bus):
    """`amrbridge sim` on vcan0: its feedback decodes (CRC, counters) and follows setpoints sent by another
    process; `cansend` on the e-stop id stops it (seen in its heartbeat)."""
    cfg = load_config(VCAN_CFG)
    proto = compile_protocol(cfg.protocol)
    enc = candump("201:7FF", "202:7FF", "701:7FF")
    before = can_receivers()
    sim = start(["sim", "--config", str(robot_yaml(tmp_path, free_port()))])
    host = vcan_bus()
    stop_sending = threading.Event()
    heartbeats = threading.Event()
    heartbeats.set()

    def host_side() -> None:  # the bridge's role, at the protocol's cycle times
        k = 0
        while not stop_sending.is_set():
            for i in (0, 1):
                for m in proto.encode_setpoint(i, 5.0, counter=k & 0xF):
                    host.send(m)
            if k % 10 == 0 and heartbeats.is_set():
                for m in proto.encode_heartbeat("OPERATIONAL", (k // 10) & 0xF):
                    host.send(m)
            k += 1
            time.sleep(0.01)

    sender = threading.Thread(target=host_side, daemon=True)
    try:
        can_receivers.wait_above(before, timeout=SLOW, proc=sim)
        sender.start()

        def left_speed() -> float:
            fbs = [proto.decode(f.arbitration_id, f.is_extended_id, f.data, f.timestamp)
                   for f in enc.frames if f.arbitration_id == 0x201]
            return fbs[-1].velocity_rad_s if fbs else 0.0

        wait_until(lambda: abs(left_speed() - 5.0) < 0.05, SLOW, "the left wheel at 5 rad/s", sim)
        frames = [f for f in enc.frames if f.arbitration_id in (0x201, 0x202)]
        decoded = [proto.decode(f.arbitration_id, False, f.data, f.timestamp) for f in frames]  # CRC checked
        assert {d.kind for d in decoded} == {FeedbackKind.ENCODER}
        counters = [d.counter for d in decoded if d.wheel == 0]
        assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:], strict=False))
        # cansend, an independent peer, sends any frame on the e-stop id: the drives stop and say so. The
        # latch clears on the next OPERATIONAL host heartbeat, so the host holds those back meanwhile.
        heartbeats.clear()
        subprocess.run([shutil.which("cansend") or "cansend", "vcan0", "000#00"], check=True, timeout=30)

        def estop_reported() -> bool:
            hbs = [proto.decode(f.arbitration_id, False, f.data, f.timestamp) for f in enc.frames
                   if f.arbitration_id == 0x701]
            return bool(hbs) and hbs[-1].state == 4  # DriveState ESTOP
        wait_until(estop_reported, 30, "DRIVE_HB_1 reporting ESTOP", sim)
        wait_until(lambda: abs(left_speed()) < 0.05, 30, "the left wheel stopped", sim)
        heartbeats.set()  # OPERATIONAL again: the drives re-enable and follow the setpoints
        wait_until(lambda: abs(left_speed() - 5.0) < 0.05, SLOW, "the left wheel back at 5 rad/s", sim)
    finally:
        stop_sending.set()
        if sender.is_alive():
            sender.join(5)
        code, _, err = stop(sim)
    assert code == 0, err


class PoseClient:
    def __init__(self, port: int) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.poses: list[dict] = []
        self.sub = self.session.declare_subscriber("amr/r1/pose",
                                                   lambda s: self.poses.append(json.loads(s.payload.to_bytes())))
        self.pub = self.session.declare_publisher("amr/r1/cmd_vel")

    def close(self) -> None:
        self.sub.undeclare()
        self.pub.undeclare()
        self.session.close()


def open_client(port: int, timeout: float) -> PoseClient:
    end = time.monotonic() + timeout
    while True:
        try:
            return PoseClient(port)
        except zenoh.ZError:
            if time.monotonic() > end:
                raise
            time.sleep(0.5)


def start_sim_and_bridge(yaml_path: Path, can_receivers) -> tuple[subprocess.Popen, subprocess.Popen]:
    """`amrbridge sim` then `amrbridge run` on vcan0, each waited for until its socket is bound."""
    before = can_receivers()
    # a generous drive watchdog: the emulated VM stalls for tens of ms at times, longer than amr_drive's 50 ms
    sim = start(["sim", "--config", str(yaml_path), "--watchdog", "0.5"])
    try:
        can_receivers.wait_above(before, timeout=SLOW, proc=sim)
        before = can_receivers()
        bridge = start(["run", "--config", str(yaml_path), "-q"])
        can_receivers.wait_above(before, timeout=SLOW, proc=bridge)
    except BaseException:
        stop(sim)
        raise
    return sim, bridge


def drive_forward(client: PoseClient, bridge: subprocess.Popen, distance: float, x0: float = 0.0) -> None:
    """Publish vx = 0.3 m/s until the pose is ``distance`` beyond ``x0``, however slow the VM is."""
    end = time.monotonic() + SLOW
    while client.poses[-1]["x"] - x0 < distance:
        if time.monotonic() > end or bridge.poll() is not None:
            pytest.fail(f"the robot did not move {distance} m: {client.poses[-1]}")
        client.pub.put(json.dumps({"vx": 0.3, "vy": 0.0, "wz": 0.0}))
        time.sleep(0.05)


def test_bridge_and_simulator_processes_and_zero_setpoints_on_sigterm(tmp_path, candump, can_receivers):
    cfg = load_config(VCAN_CFG)
    proto = compile_protocol(cfg.protocol)
    port = free_port()
    yaml_path = robot_yaml(tmp_path, port)
    setpoints = candump("101:7FF", "102:7FF")
    sim, bridge = start_sim_and_bridge(yaml_path, can_receivers)
    client = None
    try:
        client = open_client(port, SLOW)
        wait_until(lambda: bool(client.poses), SLOW, "the first pose", bridge)
        x0 = client.poses[-1]["x"]
        drive_forward(client, bridge, 0.3, x0)
        moved = client.poses[-1]["x"] - x0
        # straight ahead (a swapped or uninverted wheel would turn on the spot); on a loaded emulated VM the two
        # drives may see a setpoint or a watchdog stop a cycle apart, which costs ~0.01–0.02 rad
        assert abs(client.poses[-1]["y"]) < 0.05 and abs(client.poses[-1]["theta"]) < 0.1
        driving = [proto.decode_setpoint(can.Message(arbitration_id=f.arbitration_id, data=f.data,
                                                     is_extended_id=False)) for f in setpoints.frames]
        assert any(abs(s - 3.0) < 1e-6 for _, s, _ in driving)  # 0.3 m/s / 0.1 m = 3 rad/s, both wheels
        # SIGTERM while commands are still coming in: zero setpoints reach the bus before the bridge exits
        for _ in range(4):
            client.pub.put(json.dumps({"vx": 0.3, "vy": 0.0, "wz": 0.0}))
            time.sleep(0.05)
        n_before = len(setpoints.lines)
        code, _, err = stop(bridge)
        bridge = None
        assert code == 0, err
        after = [proto.decode_setpoint(can.Message(arbitration_id=f.arbitration_id, data=f.data,
                                                   is_extended_id=False)) for f in setpoints.frames[n_before:]]
        assert after, "no setpoint frames after SIGTERM"
        last = {w: s for w, s, _ in after if s is not None}
        assert last == {0: 0.0, 1: 0.0}, after[-6:]
    finally:
        if client is not None:
            client.close()
        if bridge is not None:
            stop(bridge)
        stop(sim)
    assert 0.3 <= moved < 0.5  # it stops at 0.3 m; the rest is the pose stream's lag (generous for a loaded VM)


def test_interface_down_and_up_faults_then_resumes_without_a_jump(tmp_path, can_receivers):
    """vcan0 set down under a running bridge: feedback stops (fault), the socket errors are survived, and
    when the interface comes back odometry resumes from where it was."""
    port = free_port()
    yaml_path = robot_yaml(tmp_path, port)
    sim, bridge = start_sim_and_bridge(yaml_path, can_receivers)
    client = None
    try:
        client = open_client(port, SLOW)
        wait_until(lambda: bool(client.poses), SLOW, "the first pose", bridge)
        drive_forward(client, bridge, 0.1)  # move a little so that a jump would show
        # let the robot come to rest (cmd_vel_timeout 0.3 s, then the wheels run down)
        wait_until(lambda: all(abs(p["vx"]) < 1e-3 for p in client.poses[-10:]), SLOW, "the robot at rest", bridge)
        x_rest = client.poses[-1]["x"]
        subprocess.run(["ip", "link", "set", "down", "vcan0"], check=True, timeout=30)
        time.sleep(1.0)  # frames received before the link went down are still processed and published
        n = len(client.poses)
        time.sleep(1.0)  # down for another second: no feedback, no poses (100 a second if it kept going)
        stalled = len(client.poses)
        subprocess.run(["ip", "link", "set", "up", "vcan0"], check=True, timeout=30)
        wait_until(lambda: len(client.poses) > stalled + 20, SLOW, "poses after the interface came back", bridge)
        assert stalled - n < 10  # (almost) nothing while down
        assert abs(client.poses[-1]["x"] - x_rest) < 0.01  # no jump from the counters that kept running
        assert bridge.poll() is None  # survived
    finally:
        subprocess.run(["ip", "link", "set", "up", "vcan0"], timeout=30)
        if client is not None:
            client.close()
        if bridge is not None:
            code, _, err = stop(bridge)
            assert code == 0, err
        stop(sim)

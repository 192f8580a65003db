"""Recording: the MCAP bag writer and the Zenoh → ROS 2 conversions (read back with rosbags' reader, the
``mcap`` package's reader and ``mcap_ros2``'s decoder, which parses the schema text in the file as Foxglove
does), ``replay --mcap``, and ``amrbridge record`` against a running bridge in another process."""

from __future__ import annotations

import asyncio
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from amrbridge import bag, messages
from amrbridge.cli import main
from amrbridge.cli.record_cmd import Recorder
from amrbridge.errors import ConfigError, ProtocolError
from tests.helpers import ROOT, free_port, test_config, wait_for, wait_until
from tests.test_ros2_wire import at_rest as bridge_at_rest

mcap_reader = pytest.importorskip("mcap.reader")
mcap_ros2 = pytest.importorskip("mcap_ros2.reader")


def read_rosbags(path: Path) -> list[tuple[str, int, object]]:
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:
        return [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]


def read_mcap_ros2(path: Path) -> list:
    return list(mcap_ros2.read_ros2_messages(str(path)))


def yaw(q) -> float:
    return 2 * math.atan2(q.z, q.w)


# ---------------------------------------------------------------------------------------------- bag writer
@pytest.mark.parametrize("name", ["run.mcap", "run_bag"])
def test_bag_round_trip_through_three_readers(tmp_path, name):
    path = tmp_path / name
    with bag.BagWriter(path) as w:
        for k in range(5):
            w.write("/amr/r1/pose", bag.POSE_STAMPED, 1_000_000_000 + k,
                    bag.pose_stamped_cdr(100.0 + k, 0.1 * k, -0.2 * k, 0.3 * k, "odom"))
            w.write("/amr/r1/status", bag.STRING, 1_000_000_000 + k, bag.string_cdr(json.dumps({"k": k})))
        w.close()  # twice is safe
    assert w.counts == {"/amr/r1/pose": 5, "/amr/r1/status": 5}
    if name.endswith(".mcap"):
        assert path.is_file() and not (tmp_path / "run.mcap.part").exists()
        file = path
    else:
        assert (path / "metadata.yaml").is_file()
        file = path / "run_bag.mcap"
    rows = read_rosbags(path)
    poses = [m for topic, _, m in rows if topic == "/amr/r1/pose"]
    assert [p.header.stamp.sec for p in poses] == [100, 101, 102, 103, 104]
    assert [p.pose.position.x for p in poses] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    assert [yaw(p.pose.orientation) for p in poses] == pytest.approx([0.0, 0.3, 0.6, 0.9, 1.2])
    with open(file, "rb") as f:
        summary = mcap_reader.make_reader(f).get_summary()
    assert summary.statistics.message_count == 10
    schemas = {s.name: s.encoding for s in summary.schemas.values()}
    assert schemas == {bag.POSE_STAMPED: "ros2msg", bag.STRING: "ros2msg"}
    decoded = read_mcap_ros2(file)
    assert [json.loads(m.ros_msg.data)["k"] for m in decoded if m.channel.topic == "/amr/r1/status"] == list(range(5))
    assert [m.ros_msg.header.frame_id for m in decoded if m.channel.topic == "/amr/r1/pose"] == ["odom"] * 5


def test_bag_refuses_to_overwrite_and_needs_its_directory(tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"")
    with pytest.raises(ConfigError, match="exists already"):
        bag.BagWriter(tmp_path / "x.mcap")
    with pytest.raises(ConfigError, match="no such directory"):
        bag.BagWriter(tmp_path / "nope" / "y.mcap")


def test_topic_names_are_ros_names():
    assert bag.topic_name("amr/r-1/pose") == "/amr/r_1/pose"


def test_pose_must_be_finite():
    with pytest.raises(ProtocolError):
        bag.pose_stamped_cdr(1.0, math.nan, 0.0, 0.0)


# ---------------------------------------------------------------------------------------------- conversions
class Sink:
    def __init__(self):
        self.rows = []

    def write(self, topic, msgtype, t, data):
        self.rows.append((topic, msgtype, t, data))


def decode(msgtype: str, data: bytes):
    return bag.typestore().deserialize_cdr(data, msgtype)


def test_every_topic_converts_to_its_message():
    sink = Sink()
    rec = Recorder(sink, "amr/r1", frame_id="map")
    odom = messages.encode_odometry_cdr(12.5, 1.0, 2.0, 0.5, 0.1, 0.0, 0.2)
    samples = [("pose", messages.encode_pose_json(12.5, 7, 1.0, 2.0, 0.5, 0.1, 0.0, 0.2), "application/json"),
               ("odom", odom, "application/cdr"),
               ("cmd_vel", b'{"vx": 0.3, "wz": -0.1}', "application/json"),
               ("cmd_vel", messages.encode_twist_cdr(0.2, 0.0, 0.4), "application/cdr"),
               ("wheels", b'[{"name":"left","speed":1.0}]', "application/json"),
               ("status", b'{"state":"running"}', "application/json"),
               ("estop", b"\xff\x00", "zenoh/bytes")]
    for k, (name, data, enc) in enumerate(samples):
        rec.on_sample(name, data, enc, False, 1000 + k)
    assert not rec.bad
    by = [(topic, msgtype) for topic, msgtype, _, _ in sink.rows]
    assert by == [("/amr/r1/pose", bag.POSE_STAMPED), ("/amr/r1/odom", bag.ODOMETRY), ("/amr/r1/cmd_vel", bag.TWIST),
                  ("/amr/r1/cmd_vel", bag.TWIST), ("/amr/r1/wheels", bag.STRING), ("/amr/r1/status", bag.STRING),
                  ("/amr/r1/estop", bag.STRING)]
    pose = decode(bag.POSE_STAMPED, sink.rows[0][3])
    assert (pose.header.frame_id, pose.header.stamp.sec, pose.header.stamp.nanosec) == ("map", 12, 500_000_000)
    assert (pose.pose.position.x, pose.pose.position.y, yaw(pose.pose.orientation)) == pytest.approx((1.0, 2.0, 0.5))
    assert sink.rows[1][3] == odom  # the bridge's own message, byte for byte
    t1, t2 = decode(bag.TWIST, sink.rows[2][3]), decode(bag.TWIST, sink.rows[3][3])
    assert (t1.linear.x, t1.angular.z, t2.linear.x, t2.angular.z) == pytest.approx((0.3, -0.1, 0.2, 0.4))
    assert decode(bag.STRING, sink.rows[5][3]).data == '{"state":"running"}'
    assert decode(bag.STRING, sink.rows[6][3]).data == "ff00"  # an undecodable e-stop is still recorded
    assert [t for _, _, t, _ in sink.rows] == list(range(1000, 1007))


@pytest.mark.parametrize("name, data, enc", [
    ("cmd_vel", b'{"vx": NaN}', "application/json"),
    ("cmd_vel", b'{"vy": "fast"}', "application/json"),
    ("cmd_vel", b"\x00\x01\x00\x00" + b"\x00" * 10, "application/cdr"),
    ("odom", b"\x00\x01\x00\x00garbage", "application/cdr"),
    ("odom", b"", "application/cdr"),
    ("pose", b'{"x": 1}', "application/json"),
    ("pose", b"\xff\xfe", "application/json"),
    ("pose", b'{"stamp": 1, "x": "a", "y": 0, "theta": 0}', "application/json"),
    ("status", b"\xff\xfe", "application/json"),
])
def test_garbage_is_counted_not_written(name, data, enc):
    sink = Sink()
    rec = Recorder(sink, "amr/r1")
    for _ in range(100):  # a flood of it
        rec.on_sample(name, data, enc, False, 1)
    assert sink.rows == [] and rec.bad == {f"/amr/r1/{name}": 100}


def test_delete_samples_are_ignored():
    sink = Sink()
    Recorder(sink, "amr/r1").on_sample("status", b"", "", True, 1)
    assert sink.rows == []


# ---------------------------------------------------------------------------------------------- replay --mcap
def test_replay_writes_its_trajectory_as_mcap(tmp_path, capsys):
    from amrbridge.config import load_config
    from tests.test_calibrate_fit import plant_log

    cfg = load_config()
    log, _ = plant_log(cfg, cfg.drive.model, tmp_path)
    out, csv = tmp_path / "replay.mcap", tmp_path / "replay.csv"
    assert main(["replay", str(log), "--csv", str(csv), "--mcap", str(out), "-q"]) == 0
    summary = json.loads(capsys.readouterr().out)
    rows = [line.split(",") for line in csv.read_text().splitlines()[1:]]
    decoded = read_mcap_ros2(out)
    odom = [m.ros_msg for m in decoded if m.channel.topic == "/amr/r1/odom"]
    pose = [m for m in decoded if m.channel.topic == "/amr/r1/pose"]
    assert len(odom) == len(pose) == summary["steps"] == len(rows)
    last = odom[-1]
    assert (last.pose.pose.position.x, last.pose.pose.position.y) == pytest.approx((summary["x"], summary["y"]))
    assert yaw(last.pose.pose.orientation) == pytest.approx(summary["theta"])
    assert (last.header.frame_id, last.child_frame_id) == ("odom", "base_link")
    # the CSV's time counts from the log's first frame, the MCAP keeps the frames' own stamps: the same steps
    span_mcap = (pose[-1].log_time_ns - pose[0].log_time_ns) * 1e-9
    assert span_mcap == pytest.approx(float(rows[-1][0]) - float(rows[0][0]), abs=2e-6)
    assert main(["replay", str(log), "--mcap", str(out), "-q"]) == 2  # not overwritten
    assert "exists already" in capsys.readouterr().err


def test_replay_mcap_carries_the_configured_covariance_diagonals(tmp_path, capsys):
    from amrbridge.config import load_config
    from tests.test_calibrate_fit import plant_log

    cfg = load_config()
    log, _ = plant_log(cfg, cfg.drive.model, tmp_path)
    out = tmp_path / "replay.mcap"
    pose_diag, twist_diag = [0.04, 0.05, 1e6, 1e6, 1e6, 0.07], [0.01, 0.02, 1e6, 1e6, 1e6, 0.03]
    assert main(["replay", str(log), "--mcap", str(out), "-q",
                 "--set", f"drive.odometry.pose_covariance_diagonal={pose_diag}",
                 "--set", f"drive.odometry.twist_covariance_diagonal={twist_diag}"]) == 0
    capsys.readouterr()
    odom = [m.ros_msg for m in read_mcap_ros2(out) if m.channel.topic == "/amr/r1/odom"]
    assert odom
    pose_cov, twist_cov = list(odom[-1].pose.covariance), list(odom[-1].twist.covariance)
    assert [pose_cov[7 * i] for i in range(6)] == pose_diag and [twist_cov[7 * i] for i in range(6)] == twist_diag


# ---------------------------------------------------------------------------------------------- end to end
def spawn(*argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "amrbridge", *argv], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
async def test_record_a_running_bridge(tmp_path):
    import zenoh

    from amrbridge.service import Bridge, State
    from amrbridge.transport.zenoh_config import loopback_config

    port = free_port()
    cfg = test_config(None, port=port)
    out = tmp_path / "run.mcap"
    async with Bridge(cfg, simulate=True) as bridge:
        runner = asyncio.create_task(bridge.run())
        while bridge.state is not State.RUNNING:
            await asyncio.sleep(0.05)
        rec = spawn("record", str(out), "--connect", f"tcp/127.0.0.1:{port}", "--prefix", cfg.key_prefix)
        session = await asyncio.to_thread(zenoh.open, loopback_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
        pub = session.declare_publisher(f"{cfg.key_prefix}/cmd_vel")
        try:
            await asyncio.sleep(1.5)  # the recorder is connected and subscribed
            for k in range(30):
                pub.put(json.dumps({"vx": 0.4, "wz": 0.01 * k}))
                await asyncio.sleep(0.05)
            pub.put(b"garbage")
            for _ in range(10):
                pub.put(json.dumps({"vx": 0.0}))
                await asyncio.sleep(0.05)
            await wait_for(lambda: bridge_at_rest(bridge), 15, "the robot at rest")  # the last odom is the final pose
            await asyncio.sleep(0.5)
        finally:
            pub.undeclare()
            await asyncio.to_thread(session.close)
        rec.send_signal(signal.SIGINT)
        stdout, stderr = await asyncio.to_thread(rec.communicate, timeout=20)
        final = bridge.pose
        bridge.stop()
        await runner
    assert rec.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary["bad"] == {"/amr/r1/cmd_vel": 1}
    decoded = read_mcap_ros2(out)
    topics = {m.channel.topic for m in decoded}
    assert {"/amr/r1/pose", "/amr/r1/odom", "/amr/r1/cmd_vel", "/amr/r1/status", "/amr/r1/wheels"} <= topics
    cmds = [m.ros_msg for m in decoded if m.channel.topic == "/amr/r1/cmd_vel"]
    assert [c.angular.z for c in cmds[:30]] == pytest.approx([0.01 * k for k in range(30)])
    odom = [m.ros_msg for m in decoded if m.channel.topic == "/amr/r1/odom"]
    assert odom[-1].pose.pose.position.x == pytest.approx(final.x, abs=1e-9)  # at rest: the last pose
    status = [json.loads(m.ros_msg.data) for m in decoded if m.channel.topic == "/amr/r1/status"]
    assert status[-1]["state"] == "running"
    log_times = [m.log_time_ns for m in decoded if m.channel.topic == "/amr/r1/pose"]
    assert log_times == sorted(log_times) and abs(log_times[-1] / 1e9 - time.time()) < 60


@pytest.mark.slow
@pytest.mark.parametrize("suffix", [".log", ".blf"])
def test_run_record_can_feeds_replay(tmp_path, suffix):
    import zenoh

    from amrbridge.transport.zenoh_config import loopback_config

    port = free_port()
    robot = tmp_path / "robot.yaml"
    text = (ROOT / "amrbridge" / "data" / "default.yaml").read_text()
    robot.write_text(text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}"))
    log = tmp_path / f"raw{suffix}"
    run = spawn("run", "-c", str(robot), "--sim", "-q", "--record-can", str(log))
    try:
        session = None
        for _ in range(100):
            try:
                session = zenoh.open(loopback_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
                break
            except Exception:  # noqa: BLE001 - not listening yet
                time.sleep(0.1)
        assert session is not None, run.stderr.read() if run.poll() is not None else "no bridge"
        poses = []
        session.declare_subscriber("amr/r1/pose", lambda s: poses.append(json.loads(s.payload.to_bytes())))
        pub = session.declare_publisher("amr/r1/cmd_vel")
        for _ in range(40):
            pub.put(json.dumps({"vx": 0.5, "wz": 0.3}))
            time.sleep(0.05)
        for _ in range(20):
            pub.put(json.dumps({"vx": 0.0}))
            time.sleep(0.05)
        # the last pose received is where the odometry ends only once the robot stands (on a loaded machine the
        # ramp down can outlast the second of zeros): wait for poses at rest, not for a fixed time
        at_rest = wait_until(lambda: len(poses) >= 3 and all(p["vx"] == 0 and p["wz"] == 0 for p in poses[-3:]), 15)
        session.close()
    finally:
        run.send_signal(signal.SIGINT)
        _, stderr = run.communicate(timeout=20)
    assert run.returncode == 0, stderr
    assert at_rest, poses[-3:]
    assert poses and poses[-1]["x"] > 0.3
    out = subprocess.run([sys.executable, "-m", "amrbridge", "replay", "-c", str(robot), str(log), "-q"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    # the same frames through the same feedback plan and step rule: the replay ends where the bridge's odometry
    # did (the batch executor integrates all steps at once: round-off, not metres)
    assert (r["x"], r["y"], r["theta"]) == pytest.approx((poses[-1]["x"], poses[-1]["y"], poses[-1]["theta"]),
                                                         abs=1e-6)
    assert r["bad"] == {} and r["ignored"] > 0  # setpoints and heartbeats are in the log too


def test_record_can_refuses_unknown_formats(tmp_path, capsys):
    code = main(["run", "--record-can", str(tmp_path / "x.pcap"), "-q"])
    err = capsys.readouterr().err
    assert code == 2 and "unknown log format '.pcap'" in err and "--record-can" in err

"""The fused encoder path (amrbridge/ingest.py) against the generic one (Protocol.decode → CounterChecker.check →
Estimator.on_encoder), on identical frame streams for every config in config/: valid frames from the firmware-side
encoders, corrupted ones (DLC, CRC, counter skips and repeats, implausible speeds and jumps, counter wrap-around,
odd timestamps, unknown ids, error and remote frames, reconnects) and hypothesis-random frames. After every frame:
the same outcome (step, or exception type, reason, message and attributes) and the same state, to the bit."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import random
import time

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from amrbridge.can.protocol import EXT_FLAG, TAU, FeedbackKind, FrameError, compile_protocol
from amrbridge.estimator import Estimator, ImplausibleFeedback
from amrbridge.ingest import encoder_handlers
from amrbridge.service.core import BridgeCore
from tests.helpers import ROOT, test_config

NAMES = sorted(p.stem for p in (ROOT / "config").glob("*.yaml"))
CONFIGS = {name: test_config(ROOT / "config" / f"{name}.yaml") for name in NAMES}
PROTOCOLS = {name: compile_protocol(cfg.protocol) for name, cfg in CONFIGS.items()}
CORRUPTIONS = ("dlc_short", "dlc_long", "bitflip", "garbage", "drop", "repeat", "jump", "gap_jump", "fast",
               "nan_speed", "same_stamp", "back_stamp", "unknown_id", "error_frame", "remote", "extended_flip",
               "reconnect")


class FakeClock:
    """The receive times handed to the core: monotonic() advances 1 ms per call, the same sequence for both."""

    def __init__(self) -> None:
        self.t = 1000.0

    def monotonic(self) -> float:
        self.t += 1e-3
        return self.t

    def __getattr__(self, name):
        return getattr(time, name)


@pytest.fixture(autouse=True)
def quiet_slip_log(caplog):
    caplog.set_level("CRITICAL", logger="amrbridge.service.core")


def key(msg: can.Message) -> int:
    return msg.arbitration_id | EXT_FLAG if msg.is_extended_id else msg.arbitration_id


# ----------------------------------------------------------------------------------------------- streams


class Stream:
    """Frames of one robot driving a changing curve: encoder frames (rolling counters, CRC) per wheel, steering
    frames of steerable wheels, drive heartbeats; ``wrap`` starts every tick counter just below its wrap."""

    def __init__(self, name: str, rng: random.Random, *, wrap: bool = False, rate: float = 1000.0) -> None:
        self.cfg, self.proto = CONFIGS[name], PROTOCOLS[name]
        self.model = self.cfg.drive.model
        self.rng, self.rate = rng, rate
        n = self.model.n_wheels
        self.pos = [0.0] * n
        self.k = 0  # time in sets
        self.n = 0  # sets sent: the rolling counters
        self.steer = list(self.model.default_steering())
        if wrap:  # 40 ticks from the end of the counter range the raw count is moving towards
            for i, (w, s) in enumerate(zip(self.proto.wheels, self.speeds()[0], strict=True)):
                c = w.counter
                if c is not None:
                    hi = (1 << (c.bits - 1)) if c.signed else (1 << c.bits)
                    lo = -hi if c.signed else 0
                    raw = hi - 40 if s * c.direction >= 0 else lo + 40
                    self.pos[i] = raw * TAU / c.ticks_per_wheel_rev * c.direction

    def speeds(self):
        j = self.k // 40
        twist = self.model.project_feasible([0.4 * math.cos(0.3 * j), 0.2 * math.sin(0.2 * j), 0.5 * math.sin(0.1 * j)])
        inv = self.model.inverse(twist, self.steer if self.steer else None)
        return [float(s) for s in inv.wheel_speeds], [float(h) for h in inv.steering]

    def set(self, corrupt: str | None = None) -> list[can.Message]:
        """One set of frames at index k; ``corrupt`` applied to one random frame of it (or the set)."""
        p, rng = self.proto, self.rng
        if corrupt == "gap_jump":  # 30 ms of silence, then wheel 0 25 rad on: plausible only over the real gap
            self.k += 30
            self.pos[0] += 25.0
        speeds, steer = self.speeds()
        stamp = self.k / self.rate
        dt = 1.0 / self.rate
        out: list[can.Message] = []
        for i, s in enumerate(speeds):
            self.pos[i] += s * dt
            vel, pos = s, self.pos[i]
            if corrupt == "jump" and i == 0:
                pos += 200.0
            if corrupt in ("fast", "nan_speed") and i == 0:
                vel = self.cfg.control.max_feedback_speed * 1.3 if corrupt == "fast" else math.nan
            try:
                out += p.encode_feedback(i, pos, vel, counter=self.n, timestamp=stamp, status=rng.randrange(16))
            except FrameError:  # beyond what the DBC can carry: send the real speed
                out += p.encode_feedback(i, pos, s, counter=self.n, timestamp=stamp)
        for k, i in enumerate(self.model.steer_indices):
            self.steer[k] = steer[k]
            out += p.encode_steering_feedback(i, steer[k], 0.1, counter=self.n, timestamp=stamp)
        if self.n % 7 == 0:
            for i in range(self.model.n_wheels):
                with contextlib.suppress(FrameError):  # a profile without drive heartbeats
                    out += p.encode_drive_heartbeat(i, 1, counter=self.n // 7, timestamp=stamp)
        self.k += 1
        self.n += 1
        if corrupt is None or corrupt in ("jump", "gap_jump", "fast", "nan_speed", "reconnect"):
            return out
        j = rng.randrange(len(out))
        m = out[j]
        data = bytearray(m.data)
        if corrupt == "dlc_short":
            out[j] = _msg(m, data[:-1])
        elif corrupt == "dlc_long":
            out[j] = _msg(m, data + b"\x00")
        elif corrupt == "bitflip":
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
            out[j] = _msg(m, data)
        elif corrupt == "garbage":
            out[j] = _msg(m, bytes(rng.randrange(256) for _ in data))
        elif corrupt == "drop":
            del out[j]
        elif corrupt == "repeat":
            out.insert(j, out[j])
        elif corrupt == "same_stamp":
            out[j] = _msg(m, data, timestamp=stamp - dt)
        elif corrupt == "back_stamp":
            out[j] = _msg(m, data, timestamp=stamp - 0.5)
        elif corrupt == "unknown_id":
            out.insert(j, can.Message(arbitration_id=0x7F0, data=bytes(8), timestamp=stamp))
        elif corrupt == "error_frame":
            out.insert(j, can.Message(arbitration_id=m.arbitration_id, is_error_frame=True, timestamp=stamp))
        elif corrupt == "remote":
            out.insert(j, can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                                      is_remote_frame=True, dlc=len(data), timestamp=stamp))
        elif corrupt == "extended_flip":
            out[j] = _msg(m, data, is_extended_id=not m.is_extended_id)
        return out


def _msg(m: can.Message, data, **change) -> can.Message:
    kw = {"arbitration_id": m.arbitration_id, "is_extended_id": m.is_extended_id, "data": bytes(data),
          "timestamp": m.timestamp, **change}
    return can.Message(**kw)


def corrupted_stream(name: str, seed: int, n_sets: int, *, wrap: bool = False, p: float = 0.25):
    """(frames of a set, reconnect after it?) for n_sets sets, a quarter of them corrupted one way or another."""
    rng = random.Random(seed)
    s = Stream(name, rng, wrap=wrap)
    for _ in range(n_sets):
        corrupt = rng.choice(CORRUPTIONS) if rng.random() < p else None
        yield s.set(corrupt), corrupt == "reconnect"


# ----------------------------------------------------------------------------------------------- the two paths


def bridges(name: str) -> tuple[BridgeCore, BridgeCore]:
    generic = BridgeCore(CONFIGS[name], PROTOCOLS[name])
    generic.feedback._fused = {}  # every frame through Protocol.decode → CounterChecker.check → Estimator.on_encoder
    fused = BridgeCore(CONFIGS[name], PROTOCOLS[name])
    assert fused.feedback._fused, f"{name}: no fused handler"
    return generic, fused


def _floats(a) -> list | None:
    return None if a is None else [float(x) for x in a]


def step_state(s) -> tuple | None:
    if s is None:
        return None
    return (s.stamp, s.seq, s.pose, s.twist, s.dt, s.residual, _floats(s.wheel_residuals), s.wheel_speeds,
            s.raw_residual)


def estimator_state(e: Estimator) -> str:
    return repr(([dataclasses.astuple(w) for w in e.wheels], e.pose, e.twist, e.seq, e._missing, e._set_stamp,
                 e._baselined, e._baseline_stamp, e._last_step_stamp, _floats(e.steering),
                 _floats(e._steering_at_step), _floats(e.weights), step_state(e.last)))


def bridge_state(b: BridgeCore) -> str:
    flags = sorted((k, f.wheel, f.value, f.detail) for k, f in b.flags.items())
    return repr((estimator_state(b.estimator), list(b.feedback.checker.last_counters), b.counters.as_dict(),
                 b.last_error, _floats(b.feedback.last_rx), _floats(b.feedback.last_hb), flags, b.state,
                 _floats(b.commanded)))


def run_bridges(name: str, sets, monkeypatch, *, batch: int = 1) -> tuple[BridgeCore, BridgeCore]:
    """Feed both bridge cores the same frames (``batch`` per on_frames call); compare after every call."""
    generic, fused = bridges(name)
    clocks = {id(generic): FakeClock(), id(fused): FakeClock()}
    n = 0
    for frames, reconnect in sets:
        for i in range(0, len(frames), batch):
            chunk = frames[i:i + batch]
            for b in (generic, fused):
                b.on_frames(list(chunk), clocks[id(b)].monotonic())
            n += len(chunk)
            assert bridge_state(fused) == bridge_state(generic), f"{name}: differs after frame {n}"
        if reconnect:  # what a reconnect does
            for b in (generic, fused):
                b.feedback.rebaseline()
    return generic, fused


def outcome(fn):
    try:
        return ("ok", step_state(fn()))
    except (FrameError, ImplausibleFeedback) as exc:
        return (type(exc).__name__, exc.reason, str(exc), getattr(exc, "arbitration_id", None),
                getattr(exc, "is_extended_id", None), getattr(exc, "frame", None), getattr(exc, "signal", None))


class Pair:
    """The two paths at function level, each with its own checker and estimator: exception objects compared."""

    def __init__(self, name: str) -> None:
        cfg, self.proto = CONFIGS[name], PROTOCOLS[name]
        mk = lambda: Estimator(cfg.drive.model, cfg.drive.odometry.integration,  # noqa: E731
                               max_speed=cfg.control.max_feedback_speed)
        self.est_g, self.est_f = mk(), mk()
        self.chk_g, self.chk_f = self.proto.new_counter_checker(), self.proto.new_counter_checker()
        self.rx_g, self.rx_f = [0.0] * cfg.drive.model.n_wheels, [0.0] * cfg.drive.model.n_wheels
        self.handlers = encoder_handlers(self.proto, self.chk_f, self.est_f, self.rx_f)
        self.fused_frames = 0

    def generic(self, m: can.Message):
        fb = self.chk_g.check(self.proto.decode(m.arbitration_id, m.is_extended_id, m.data, m.timestamp))
        assert fb.kind is FeedbackKind.ENCODER
        step = self.est_g.on_encoder(fb.wheel, fb.timestamp, raw_count=fb.raw_count, counter_spec=fb.counter_spec,
                                     position=fb.position_rad, velocity=fb.velocity_rad_s, status=fb.status)
        self.rx_g[fb.wheel] = m.timestamp
        return step

    def feed(self, m: can.Message) -> None:
        h = self.handlers.get(key(m))
        if h is None or m.is_error_frame:
            return
        self.fused_frames += 1
        want = outcome(lambda: self.generic(m))
        got = outcome(lambda: h(m.data, m.timestamp, m.timestamp))
        assert got == want
        assert estimator_state(self.est_f) == estimator_state(self.est_g)
        assert self.chk_f.last_counters == self.chk_g.last_counters
        assert repr(self.rx_f) == repr(self.rx_g)

    def reset(self) -> None:
        for e, c in ((self.est_g, self.chk_g), (self.est_f, self.chk_f)):
            e.rebaseline()
            c.reset()


# ----------------------------------------------------------------------------------------------- tests


def test_every_config_has_fused_handlers_for_exactly_its_encoder_messages():
    for name in NAMES:
        proto = PROTOCOLS[name]
        b = BridgeCore(CONFIGS[name], proto)
        want = {lay.key for lay in proto.rx_layouts if lay.kind is FeedbackKind.ENCODER}
        assert all(lay.state < 0 and lay.error_code < 0 for lay in proto.rx_layouts if lay.key in want)
        assert set(b.feedback._fused) == want, name
        assert len(proto.rx_layouts) == len(proto.rx_messages)
        assert [lay.source for lay in proto.rx_layouts] == list(range(len(proto.rx_messages)))


@pytest.mark.parametrize("name", NAMES)
def test_valid_frames_same_state_and_the_fused_path_is_taken(name, monkeypatch):
    generic, fused = bridges(name)
    calls = {"n": 0}

    def counted(h):
        def wrapper(*a):
            calls["n"] += 1
            return h(*a)
        return wrapper

    fused.feedback._fused = {k: counted(h) for k, h in fused.feedback._fused.items()}
    stream = Stream(name, random.Random(1))
    frames = [f for _ in range(300) for f in stream.set()]
    clock = FakeClock()
    for i in range(0, len(frames), 16):
        generic.on_frames(frames[i:i + 16], clock.monotonic())
    clock.t = 1000.0
    for i in range(0, len(frames), 16):
        fused.on_frames(frames[i:i + 16], clock.monotonic())
    n_enc = sum(1 for f in frames if key(f) in fused.feedback._fused)
    assert calls["n"] == n_enc > 0
    assert not generic.counters.bad_frames and generic.counters.poses > 250
    assert bridge_state(fused) == bridge_state(generic)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("wrap", [False, True], ids=["plain", "wrap"])
def test_corrupted_streams_frame_by_frame(name, wrap, monkeypatch):
    generic, fused = run_bridges(name, corrupted_stream(name, seed=hash((name, wrap)) & 0xFFFF, n_sets=400,
                                                       wrap=wrap), monkeypatch)
    bad = generic.counters.bad_frames
    assert generic.counters.poses > 100 and sum(bad.values()) > 10, dict(bad)
    assert fused.counters.as_dict() == generic.counters.as_dict()


@pytest.mark.parametrize("name", ["differential", "mecanum", "vesc_differential", "steered", "skid_steer"])
def test_corrupted_streams_in_batches(name, monkeypatch):
    run_bridges(name, corrupted_stream(name, seed=7, n_sets=400, wrap=True), monkeypatch, batch=13)


@pytest.mark.parametrize("name", NAMES)
def test_function_level_same_exceptions_and_state(name):
    pair = Pair(name)
    for wrap in (False, True):
        for frames, reconnect in corrupted_stream(name, seed=3, n_sets=400, wrap=wrap, p=0.4):
            for m in frames:
                pair.feed(m)
            if reconnect:
                pair.reset()
        pair.reset()
    assert pair.fused_frames > 500


def test_counter_wrap_is_crossed_and_counter_errors_are_seen():
    """The wrap streams really cross the int32 tick wrap, and the corruptions really give every reason."""
    s = Stream("differential", random.Random(0), wrap=True)
    raws = []
    proto = PROTOCOLS["differential"]
    for _ in range(100):
        for m in s.set():
            fb = proto.decode(m.arbitration_id, m.is_extended_id, m.data, m.timestamp)
            if fb.kind is FeedbackKind.ENCODER and fb.wheel == 0:
                raws.append(fb.raw_count)
    assert max(raws) > 2**31 - 400 and min(raws) < -2**31 + 400
    pair = Pair("differential")
    reasons = []
    for frames, _ in corrupted_stream("differential", seed=11, n_sets=600, wrap=True, p=0.5):
        for m in frames:
            h = pair.handlers.get(key(m))
            if h is not None and not m.is_error_frame:
                try:
                    h(m.data, m.timestamp, 0.0)
                except (FrameError, ImplausibleFeedback) as exc:
                    reasons.append(exc.reason)
    assert {"bad_dlc", "crc", "counter", "implausible"} <= set(reasons)


# ----------------------------------------------------------------------------------------------- hypothesis

HYPO = ["differential", "mecanum", "vesc_differential", "steered", "omni"]


@st.composite
def frame_on(draw, name: str, valid: list[can.Message]):
    """A valid frame of the stream, a mutation of one, or random bytes on a consumed id."""
    proto = PROTOCOLS[name]
    choice = draw(st.integers(0, 3))
    if choice == 0:
        return draw(st.sampled_from(valid))
    base = draw(st.sampled_from(valid))
    if choice == 1:
        data = bytearray(base.data)
        if data:
            data[draw(st.integers(0, len(data) - 1))] ^= draw(st.integers(1, 255))
        return _msg(base, data, timestamp=draw(st.floats(0, 10)))
    cid = draw(st.sampled_from(proto.rx_ids))
    size = draw(st.integers(0, 9))
    return can.Message(arbitration_id=cid.arbitration_id, is_extended_id=cid.is_extended_id,
                       data=draw(st.binary(min_size=size, max_size=size)),
                       timestamp=draw(st.floats(0, 1e6, allow_nan=False)))


def _hypothesis_test(name: str):
    s = Stream(name, random.Random(5))
    valid = [m for _ in range(60) for m in s.set()]

    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(frames=st.lists(frame_on(name, valid), min_size=1, max_size=60))
    def run(frames):
        pair = Pair(name)
        for m in valid[:len(valid) // 2]:  # a baselined robot first, then the drawn frames
            pair.feed(m)
        for m in frames:
            pair.feed(m)

    run()


@pytest.mark.parametrize("name", HYPO)
def test_hypothesis_random_frames(name):
    _hypothesis_test(name)


def test_fast_record_constructors_equal_the_dataclass_constructors():
    from amrbridge.estimator import OdometryStep, _new_step, _new_twist
    from amrbridge.odometry import Pose2D, Twist2D

    tw = _new_twist(0.1, -0.0, math.nan)
    assert type(tw) is Twist2D and repr(tw) == repr(Twist2D(0.1, -0.0, math.nan))
    args = (1.5, 3, Pose2D(1.0, 2.0, 0.5), Twist2D(0.1, 0.2, 0.3), 1e-3, 0.25, None, (1.0, -2.0), 0.5)
    st_ = _new_step(*args)
    assert type(st_) is OdometryStep and st_ == OdometryStep(*args) and hash(st_) == hash(OdometryStep(*args))
    with pytest.raises(dataclasses.FrozenInstanceError):
        st_.seq = 4
    from amrbridge.odometry import _new_pose, positional_new

    pose = _new_pose(1.0, -2.0, 0.25)
    assert type(pose) is Pose2D and pose == Pose2D(1.0, -2.0, 0.25) and hash(pose) == hash(Pose2D(1.0, -2.0, 0.25))
    with pytest.raises(dataclasses.FrozenInstanceError):
        pose.x = 0.0

    @dataclasses.dataclass(frozen=True, slots=True)
    class Checked:
        v: float

        def __post_init__(self) -> None:
            if self.v < 0:
                raise ValueError("negative")

    assert positional_new(Checked) is Checked  # a __post_init__ is never skipped

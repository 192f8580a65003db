"""Fuzzing the bridge's real input paths: CAN frames and command payloads. No exception escapes, every input
is accounted for, and nothing that fails validation can become a setpoint."""

from __future__ import annotations

import json
import math

import can
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from amrbridge.can.protocol import compile_protocol
from amrbridge.messages import encode_twist_cdr
from amrbridge.service.core import BridgeCore
from tests.helpers import ROOT, test_config

CONFIGS = {name: test_config(ROOT / "config" / f"{name}.yaml") for name in ("differential", "mecanum", "steered",
                                                                          "vesc_differential")}


PROTOCOLS = {name: compile_protocol(cfg.protocol) for name, cfg in CONFIGS.items()}


def rx_ids(name) -> list[tuple[int, bool]]:
    return [(c.arbitration_id, c.is_extended_id) for c in PROTOCOLS[name].rx_ids]


@st.composite
def frames(draw, ids):
    """Random frames, half of them on ids the bridge consumes (so they reach the decoders)."""
    fd = draw(st.booleans())
    if draw(st.booleans()):
        arb, ext = draw(st.sampled_from(ids))
    else:
        ext = draw(st.booleans())
        arb = draw(st.integers(0, 0x1FFFFFFF if ext else 0x7FF))
    size = draw(st.sampled_from([0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64] if fd else list(range(9))))
    return can.Message(arbitration_id=arb, is_extended_id=ext, data=draw(st.binary(min_size=size, max_size=size)),
                       is_remote_frame=draw(st.booleans()) and not fd, is_error_frame=draw(st.booleans()),
                       is_fd=fd, timestamp=draw(st.floats(0, 1e9)))


def _fuzz_frames(name):
    cfg = CONFIGS[name]
    ids = rx_ids(name)

    @settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(batch=st.lists(frames(ids), min_size=1, max_size=40))
    def run(batch):
        core = BridgeCore(cfg, PROTOCOLS[name])
        core.on_frames(batch, 0.0)  # as the reader delivers batches
        c = core.counters
        assert c.frames == len(batch)
        assert c.feedback + sum(c.bad_frames.values()) + c.error_frames == len(batch)  # every frame accounted
        assert set(c.bad_frames) <= {"unknown_id", "bad_dlc", "counter", "crc", "range", "unsupported", "implausible"}
        p = core.estimator.pose
        assert all(math.isfinite(v) for v in (p.x, p.y, p.theta))
        assert c.setpoint_frames == 0 and not any(core.commanded)  # frames never cause setpoints

    run()


def test_fuzz_frames_differential():
    _fuzz_frames("differential")


def test_fuzz_frames_mecanum_odrive():
    _fuzz_frames("mecanum")


def test_fuzz_frames_steered():
    _fuzz_frames("steered")


def test_fuzz_frames_vesc_extended_ids():
    _fuzz_frames("vesc_differential")


json_values = st.recursive(st.none() | st.booleans() | st.floats(allow_nan=True, allow_infinity=True)
                           | st.integers() | st.text(max_size=8),
                           lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner,
                                                                                         max_size=3), max_leaves=8)
payloads = st.one_of(
    st.binary(max_size=200),
    json_values.map(lambda v: json.dumps(v).encode()),
    st.dictionaries(st.sampled_from(["vx", "vy", "wz", "x", "clear"]), json_values, max_size=4)
    .map(lambda d: json.dumps(d).encode()),
    st.tuples(st.floats(), st.floats(), st.floats()).map(lambda t: encode_twist_cdr(*t)),
    st.binary(min_size=4097, max_size=5000),
)
encodings = st.sampled_from([None, "", "application/json", "text/plain;utf-8", "application/cdr", "zenoh/bytes",
                             "application/cbor", "text/json"])


@settings(max_examples=400, deadline=None)
@given(samples=st.lists(st.tuples(payloads, encodings), min_size=1, max_size=10))
def test_fuzz_commands(samples):
    cfg = CONFIGS["differential"]
    core = BridgeCore(cfg, PROTOCOLS["differential"])
    caps = cfg.safety.commands
    length = 0.25  # m: differential.yaml's wheels sit wheel_separation / 2 from the centre
    for payload, enc in samples:
        verdict = core.on_cmd_vel(payload, enc or "", 0.0)
        assert (verdict.command is not None) + (verdict.refused is not None) + (verdict.bad is not None) == 1
        cmd = core.command
        if cmd is not None:  # whatever was accepted is finite, within the caps and feasible
            v = np.array([cmd.vx, cmd.vy, cmd.wz])
            assert np.isfinite(v).all()
            assert max(abs(cmd.vx), abs(cmd.vy)) <= caps.max_linear and abs(cmd.wz) <= caps.max_angular
            # the one tolerance rule (kinematics/tolerance.py): 1e-3 of the speed scale + 1e-9 m/s
            tol = 1e-3 * (math.hypot(cmd.vx, cmd.vy) + abs(cmd.wz) * length) + 1e-9
            assert core.model.infeasibility(v) <= tol
    c = core.counters
    assert c.commands + sum(c.bad_commands.values()) + sum(c.refused_commands.values()) == len(samples)

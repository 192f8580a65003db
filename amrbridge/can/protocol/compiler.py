"""The compiler: a protocol spec (profile + wheel mapping) and a cantools Database → a frozen :class:`Protocol`.

:func:`compile_database` resolves every message and signal each wheel needs (ConfigError naming the path
otherwise), checks units, ids and ownership, and precompiles every frame's decoder, CRC and encoder. It reads
no file: the Database comes in memory — loaded from a DBC by the shell (:mod:`amrbridge.can.dbc`), or generated
(e.g. from a CANopen object dictionary).

Encoding never clips or wraps a physical value: NaN, inf and values outside the DBC range raise
:class:`FrameError` with ``reason == "range"``. Rolling counters (``counter=``) are taken modulo their range.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from types import MappingProxyType
from typing import Any

from amrbridge.can import profiles as P
from amrbridge.can.fastdecode import compile_decoder, crc8_sae_j1850_state, make_crc8_sae_j1850
from amrbridge.can.fastencode import compile_encoder
from amrbridge.can.profiles import ProtocolSpec
from amrbridge.can.protocol.compiled import Protocol
from amrbridge.can.protocol.frames import CommandPlan, Frame, Role, RxRoles, WheelPlan, frame_guard
from amrbridge.can.protocol.host import feedback_decoder
from amrbridge.can.protocol.layouts import RxLayout
from amrbridge.can.protocol.records import (
    TAU,
    CanId,
    CommandKind,
    CounterSpec,
    Feedback,
    FeedbackKind,
    FeedbackStatus,
    RxMessage,
    WheelProtocol,
)
from amrbridge.errors import ConfigError

__all__ = ["IN_MEMORY", "compile_database"]

#: ``Protocol.dbc_path`` of a protocol compiled from a Database that came from no file.
IN_MEMORY = "<in-memory>"

_FLAG_BITS = {"flag_enabled": FeedbackStatus.ENABLED, "flag_fault": FeedbackStatus.FAULT,
              "flag_overcurrent": FeedbackStatus.OVERCURRENT,
              "flag_encoder_error": FeedbackStatus.ENCODER_ERROR}
_RX_SIGNAL_KEYS = ("position", "velocity", "steering_angle", "steering_rate", "heartbeat_state",
                   "heartbeat_error")
#: the roles whose values the decoder range-checks
_CHECKED = ("position", "velocity", "steering_angle", "steering_rate", "heartbeat_state")
_CMD_SIGNAL_KEYS = ("setpoint_velocity", "setpoint_steering", "setpoint_mode", "enable_state",
                    "host_heartbeat_state")


def compile_database(spec: ProtocolSpec, database: Any, *, source: str = "protocol",
                     origin: str = IN_MEMORY) -> Protocol:
    """Resolve every wheel's messages and signals of ``spec`` in the cantools ``database``.

    ``source`` prefixes ConfigError paths, e.g. ``protocol.wheels[1].messages.velocity: signal 'Vel' not in
    message 'MY_ENC' (dbc/x.dbc)``; ``origin`` names the database in messages (a file path, or IN_MEMORY)."""
    return _Compiler(spec, database, origin, source).run()


class _Compiler:
    def __init__(self, spec: ProtocolSpec, db: Any, origin: str, source: str) -> None:
        self.spec, self.db, self.origin, self.source = spec, db, origin, source
        self.frames: dict[str, Frame] = {}
        self.rx_owner: dict[int, str] = {}
        self.tx_owner: dict[str, tuple[str, str]] = {}  # message -> (wheel path, key)
        self.rx_plans: list[RxRoles] = []
        self.rx_meta: list[RxMessage] = []
        self.handlers: dict[int, Callable[[bytes | bytearray, float], Feedback]] = {}
        self.layouts: list[RxLayout] = []
        self.commands: dict[str, dict[str, Any]] = {}  # message -> command plan parts
        self.estop: dict[str, Frame] = {}
        self.host_hb: dict[str, tuple[Frame, str | None]] = {}

    # ---- helpers -------------------------------------------------------------------------------------

    def fail(self, path: str, message: str) -> ConfigError:
        return ConfigError(message, path=f"{self.source}.{path}")

    def frame(self, message: Any, checked: set[str], counter: Any, crc: Any) -> Frame:
        """The compiled frame of ``message`` (built once; shared broadcast frames are reused)."""
        if message.name in self.frames:
            return self.frames[message.name]
        cid = CanId(message.frame_id, bool(message.is_extended_frame))
        base = {s.name: _start_value(s) for s in message.signals}
        crc_fn = crc_init = None
        if crc is not None:
            prefix = message.frame_id.to_bytes(4 if cid.is_extended_id else 2, "little")
            crc_fn, crc_init = make_crc8_sae_j1850(prefix, message.length - 1), crc8_sae_j1850_state(prefix)
        guard = frame_guard(cid, message.name, message.length, crc_fn)
        frame = Frame(message, cid, MappingProxyType(base), None if counter is None else counter.name,
                      None if counter is None else 1 << counter.length, crc_fn, crc_init,
                      compile_decoder(message, checked=checked, guard=guard),
                      frozenset(s.name for s in message.signals if s.is_float and s.length == 32),
                      compile_encoder(message))
        self.frames[message.name] = frame
        return frame

    # ---- main ----------------------------------------------------------------------------------------

    def run(self) -> Protocol:
        wheels, plans = [], []
        for i in range(len(self.spec.wheels)):
            info, plan = self.wheel(i)
            wheels.append(info)
            plans.append(plan)
        commands = {}
        for name, parts in self.commands.items():
            frame = self.frames[name]
            commands[frame.can_id.key] = CommandPlan(frame, parts["kind"], parts["wheel"],
                                                     MappingProxyType(parts["roles"]), parts.get("mode_steer"),
                                                     parts.get("enable_off"))
        tx_ids = tuple(sorted({p.frame.can_id for p in commands.values()}))
        return Protocol(self.spec.profile, self.origin, self.db, tuple(wheels), tuple(self.rx_meta), tx_ids,
                        tuple(self.layouts), MappingProxyType(self.handlers), tuple(plans),
                        tuple(self.estop.values()), tuple(self.host_hb.values()), MappingProxyType(commands))

    def wheel(self, i: int) -> tuple[WheelProtocol, WheelPlan]:
        spec, link = self.spec, self.spec.wheels[i]
        wpath = f"wheels[{i}]"
        user = dict(link.messages or {})
        merged = spec.wheel_messages(i)
        dbc = self.origin

        def where(key: str) -> str:
            return f"{wpath}.messages.{key}"

        def origin(key: str) -> str:
            return "" if key in user else f", default of profile {spec.profile!r}"

        if not link.steering:
            for key in P.STEERING_KEYS:
                if key in user:
                    raise self.fail(where(key), "steering messages mapped but the wheel has steering: false")
                merged.pop(key, None)

        msgs: dict[str, Any] = {}
        for key in P.RX_MESSAGE_KEYS + P.TX_MESSAGE_KEYS:
            if key in merged:
                try:
                    msgs[key] = self.db.get_message_by_name(merged[key])
                except KeyError:
                    raise self.fail(where(key),
                                    f"message {merged[key]!r} not in {dbc}{origin(key)}") from None
        sigs: dict[str, tuple[Any, Any]] = {}
        for key, homes in P.SIGNAL_HOME.items():
            if key not in merged:
                continue
            home = next((h for h in homes if h in msgs), None)
            if home is None:
                raise self.fail(where(key), f"needs messages.{homes[-1]} (the message it lives in)")
            msg = msgs[home]
            sig = _signal(msg, merged[key])
            if sig is None:
                raise self.fail(where(key),
                                f"signal {merged[key]!r} not in message {msg.name!r} ({dbc}{origin(key)})")
            if sig.multiplexer_ids is not None or sig.is_multiplexer:
                raise self.fail(where(key), f"signal {msg.name}.{sig.name} is multiplexed; not supported")
            sigs[key] = (msg, sig)
        distinct = list({m.name: m for m in msgs.values()}.values())
        anywhere: dict[str, dict[str, Any]] = {}
        for key in P.ANY_MESSAGE_SIGNAL_KEYS:
            if key not in merged:
                continue
            found = {m.name: s for m in distinct if (s := _signal(m, merged[key])) is not None}
            if not found:
                names = ", ".join(m.name for m in distinct)
                raise self.fail(where(key),
                                f"signal {merged[key]!r} not in any mapped message ({names}) ({dbc})")
            if key == "crc":
                for name, s in found.items():
                    m = self.db.get_message_by_name(name)
                    if s.length != 8 or s.is_signed or s.is_float or s.start // 8 != m.length - 1 or (
                            s.start % 8 != (7 if s.byte_order == "big_endian" else 0)):
                        raise self.fail(where(key),
                                        f"CRC signal {name}.{s.name} must be the unsigned last byte")
            anywhere[key] = found
        values: dict[str, int] = {}
        for key, sigkey in P.VALUE_OF.items():
            if key not in merged:
                continue
            if sigkey not in sigs:
                raise self.fail(where(key), f"needs messages.{sigkey}")
            values[key] = _choice(sigs[sigkey][1], merged[key], partial(self.fail, where(key)))

        # what every wheel needs
        if "feedback" not in msgs:
            raise self.fail(where("feedback"), "missing: every wheel needs its encoder feedback message")
        if "position" not in sigs and "velocity" not in sigs:
            raise self.fail(where("velocity"), "missing: feedback needs a position or velocity signal")
        for key in ("setpoint", "setpoint_velocity"):
            if key not in merged:
                raise self.fail(where(key), "missing: every wheel needs a velocity setpoint")
        if link.steering:
            for key in ("steering_feedback", "steering_angle", "setpoint_steering"):
                if key not in merged:
                    raise self.fail(where(key), f"missing: steering wheel needs it (profile {spec.profile!r} "
                                                "has no steering frames; map them in messages)")
        mode_keys = ["setpoint_mode_velocity"] + (["setpoint_mode_steer"] if link.steering else [])
        needs = {"setpoint_mode": mode_keys,
                 "enable": ["enable_state", "enable_on", "enable_off"]}
        for key, required in needs.items():
            for r in required:
                if key in merged and r not in merged:
                    raise self.fail(where(r), f"missing: needed with messages.{key}")

        # units → factors (SI per physical DBC unit)
        sign = -1.0 if link.invert else 1.0
        counter_spec = None
        factors: dict[str, float] = {}
        for key, (msg, sig) in sigs.items():
            unit = sig.unit or ""
            label = f"signal {msg.name}.{sig.name} has unit {unit!r}"
            if key == "position" and unit in P.TICK_UNITS:
                ticks = spec.ticks_per_rev(i)
                if ticks is None:
                    raise self.fail(f"{wpath}.ticks_per_rev",
                                    f"required: {msg.name}.{sig.name} counts ticks ({dbc})")
                if sig.is_float or sig.scale != 1 or sig.offset != 0:
                    raise self.fail(where(key), f"{label} but is not a raw integer counter")
                counter_spec = CounterSpec(sig.length, sig.is_signed, ticks * link.gear_ratio, int(sign))
                factors[key] = sign * TAU / counter_spec.ticks_per_wheel_rev
            elif key in ("position", "steering_angle", "setpoint_steering"):
                if unit not in P.ANGLE_UNITS:
                    extra = " | ticks" if key == "position" else ""
                    raise self.fail(where(key), f"{label}; expected {' | '.join(P.ANGLE_UNITS)}{extra}")
                drive = key == "position"
                factors[key] = P.ANGLE_UNITS[unit] * (sign / link.gear_ratio if drive else 1.0)
            elif key in ("velocity", "steering_rate", "setpoint_velocity"):
                drive = key != "steering_rate"
                if drive and unit in P.ERPM_UNITS:
                    base = TAU / 60.0 / link.pole_pairs
                elif unit in P.RATE_UNITS:
                    base = P.RATE_UNITS[unit]
                else:
                    extra = " | ERPM" if drive else ""
                    raise self.fail(where(key), f"{label}; expected {' | '.join(P.RATE_UNITS)}{extra}")
                factors[key] = base * (sign / link.gear_ratio if drive else 1.0)
            else:
                factors[key] = 1.0

        def roles_in(msg: Any, keys: tuple[str, ...]) -> dict[str, Role]:
            return {k: Role(sigs[k][1].name, factors[k]) for k in keys if k in sigs and sigs[k][0] is msg}

        def extras(msg: Any) -> tuple[Any, Any]:
            return anywhere.get("counter", {}).get(msg.name), anywhere.get("crc", {}).get(msg.name)

        # rx frames
        rx_plans = []
        for msg in {msgs[k].name: msgs[k] for k in P.RX_MESSAGE_KEYS if k in msgs}.values():
            roles = roles_in(msg, _RX_SIGNAL_KEYS)
            cid = CanId(msg.frame_id, bool(msg.is_extended_frame))
            key = next(k for k in P.RX_MESSAGE_KEYS if k in msgs and msgs[k] is msg)
            if cid.key in self.rx_owner or msg.name in self.tx_owner:
                other = self.rx_owner.get(cid.key) or self.tx_owner[msg.name][0]
                raise self.fail(where(key), f"message {msg.name!r} already used by {self.source}.{other}")
            self.rx_owner[cid.key] = wpath
            flags = tuple((s.name, int(_FLAG_BITS[k])) for k in _FLAG_BITS
                          if (s := anywhere.get(k, {}).get(msg.name)) is not None)
            counter, crc = extras(msg)
            checked = {r.signal for k, r in roles.items() if k in _CHECKED}
            frame = self.frame(msg, checked, counter, crc)
            kind = (FeedbackKind.ENCODER if {"position", "velocity"} & roles.keys() else
                    FeedbackKind.STEERING if {"steering_angle", "steering_rate"} & roles.keys() else
                    FeedbackKind.HEARTBEAT)
            plan = RxRoles(frame, kind, len(self.rx_plans), MappingProxyType(roles), flags)
            self.rx_plans.append(plan)
            rx_plans.append(plan)
            self.rx_meta.append(RxMessage(cid, msg.name, i, kind, msg.length,
                                          msg.cycle_time / 1000.0 if msg.cycle_time else None,
                                          frame.counter_modulus, frame.decoder.fast))
            layout = _rx_layout(plan, cid.key, i, values.get("heartbeat_enabled_state"),
                                counter_spec if "position" in roles else None)
            self.layouts.append(layout)
            self.handlers[cid.key] = feedback_decoder(layout)

        # tx frames
        tx: dict[str, Frame] = {}
        for key in P.TX_MESSAGE_KEYS:
            if key not in msgs:
                continue
            msg = msgs[key]
            shared = key in P.SHARED_TX_KEYS
            owner = self.tx_owner.get(msg.name)
            cid = CanId(msg.frame_id, bool(msg.is_extended_frame))
            if cid.key in self.rx_owner:
                raise self.fail(where(key), f"message {msg.name!r} is received from the drives "
                                            f"({self.source}.{self.rx_owner[cid.key]})")
            if owner is not None and owner[0] != wpath and not (shared and owner[1] == key):
                raise self.fail(where(key), f"message {msg.name!r} already used by {self.source}.{owner[0]}")
            if owner is None:
                self.tx_owner[msg.name] = (wpath, key)
            if msg.name not in tx:
                counter, crc = extras(msg)
                # the firmware side checks every signal of what it receives
                tx[msg.name] = self.frame(msg, {s.name for s in msg.signals}, counter, crc)
            parts = self.commands.setdefault(msg.name, {"kind": None, "wheel": i, "roles": {}})
            cmd_kind = {"setpoint": CommandKind.SETPOINT, "steering_setpoint": CommandKind.SETPOINT,
                        "enable": CommandKind.ENABLE, "estop": CommandKind.ESTOP,
                        "host_heartbeat": CommandKind.HOST_HEARTBEAT}[key]
            if parts["kind"] is None or cmd_kind < parts["kind"]:
                parts["kind"] = cmd_kind
            if owner is not None and owner[0] != wpath:
                parts["wheel"] = None  # a broadcast frame shared by several wheels
            parts["roles"].update(roles_in(msg, _CMD_SIGNAL_KEYS))
            if "setpoint_mode_steer" in values and key == "setpoint":
                parts["mode_steer"] = values["setpoint_mode_steer"]
            if key == "enable":
                parts["enable_off"] = values["enable_off"]
            if key == "estop":
                self.estop.setdefault(msg.name, tx[msg.name])
            if key == "host_heartbeat":
                state = sigs.get("host_heartbeat_state")
                self.host_hb.setdefault(msg.name, (tx[msg.name], None if state is None else state[1].name))

        sp = tx[msgs["setpoint"].name]
        steer_msg = sigs["setpoint_steering"][0] if "setpoint_steering" in sigs else None
        separate = steer_msg is not None and steer_msg.name != sp.message.name
        wheel_plan = WheelPlan(
            setpoint=sp,
            velocity=Role(sigs["setpoint_velocity"][1].name, factors["setpoint_velocity"]),
            mode=sigs["setpoint_mode"][1].name if "setpoint_mode" in sigs else None,
            mode_velocity=values.get("setpoint_mode_velocity"),
            mode_steer=values.get("setpoint_mode_steer"),
            steer_frame=tx[steer_msg.name] if steer_msg is not None and separate else None,
            steer=(Role(sigs["setpoint_steering"][1].name, factors["setpoint_steering"])
                   if steer_msg else None),
            enable=tx[msgs["enable"].name] if "enable" in msgs else None,
            enable_state=sigs["enable_state"][1].name if "enable_state" in sigs else None,
            enable_on=values.get("enable_on"),
            enable_off=values.get("enable_off"),
            rx=tuple(rx_plans),
            counter=counter_spec,
        )
        info = WheelProtocol(i, link.wheel, link.node_id, bool(link.steering), link.gear_ratio, link.invert,
                             counter_spec, MappingProxyType(merged))
        return info, wheel_plan


def _signal(message: Any, name: str) -> Any:
    try:
        return message.get_signal_by_name(name)
    except KeyError:
        return None


def _choice(signal: Any, name: str, fail: Callable[[str], ConfigError]) -> int:
    choices = signal.choices or {}
    for number, text in choices.items():
        if str(text) == name:
            return int(number)
    try:
        return int(name, 0)
    except ValueError:
        known = ", ".join(str(t) for t in choices.values()) or "none"
        raise fail(f"{name!r} is not a value of signal {signal.name!r} (VAL_: {known})") from None


def _start_value(signal: Any) -> float:
    """The physical value sent for an unmapped signal: GenSigStartValue, else 0, else the minimum."""
    if signal.raw_initial is not None:
        return signal.conversion.raw_to_scaled(signal.raw_initial, decode_choices=False)
    lo, hi = signal.minimum, signal.maximum
    if (lo is None or lo <= 0) and (hi is None or hi >= 0):
        return 0
    return lo if lo is not None else hi


def _rx_layout(plan: RxRoles, key: int, wheel: int, enabled_state: int | None,
               counter: CounterSpec | None) -> RxLayout:
    frame = plan.frame
    names = frame.decoder.names

    def index(role_key: str) -> tuple[int, float]:
        role = plan.roles.get(role_key)
        return (-1, 0.0) if role is None else (names.index(role.signal), role.factor)

    i_pos, k_pos = index("position")
    i_vel, k_vel = index("velocity")
    i_ang, k_ang = index("steering_angle")
    i_rate, k_rate = index("steering_rate")
    return RxLayout(key, plan.source, frame.message.name, wheel, plan.kind, frame.message.length, frame.crc,
                    frame.crc_init, frame.decoder.unpack, frame.error, i_pos, k_pos, i_vel, k_vel, i_ang, k_ang,
                    i_rate, k_rate, index("heartbeat_state")[0], index("heartbeat_error")[0], enabled_state,
                    names.index(frame.counter) if frame.counter else -1, frame.counter_modulus,
                    tuple((names.index(signal), bit) for signal, bit in plan.flags),
                    counter if i_pos >= 0 else None, frame.decoder.layouts)

"""The compiled protocol: frozen lookup tables with the host codec and the drive codec on top."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from amrbridge.can.protocol.drive import DriveCodec
from amrbridge.can.protocol.frames import CommandPlan, Frame, WheelPlan
from amrbridge.can.protocol.host import HostCodec
from amrbridge.can.protocol.layouts import RxLayout
from amrbridge.can.protocol.records import CanId, Feedback, RxMessage, WheelProtocol

__all__ = ["Protocol"]


@dataclass(frozen=True, slots=True)
class Protocol(HostCodec, DriveCodec):
    """A compiled, immutable CAN protocol (build it with :func:`~amrbridge.can.protocol.compile_protocol`).

    ``dbc_path`` names where the database came from (a file, or ``<in-memory>``); ``rx_layouts`` is the
    public table of every consumed message, in ``rx_messages`` order. The fields starting with ``_`` are the
    codecs' own tables."""

    profile: str
    dbc_path: str
    database: Any = field(repr=False)  # the cantools Database it was compiled from
    wheels: tuple[WheelProtocol, ...] = field(repr=False)
    rx_messages: tuple[RxMessage, ...] = field(repr=False)
    tx_ids: tuple[CanId, ...] = field(repr=False)
    rx_layouts: tuple[RxLayout, ...] = field(repr=False)
    _rx: Mapping[int, Callable[[bytes | bytearray, float], Feedback]] = field(repr=False)
    _plans: tuple[WheelPlan, ...] = field(repr=False)
    _estop: tuple[Frame, ...] = field(repr=False)
    _host_heartbeat: tuple[tuple[Frame, str | None], ...] = field(repr=False)
    _commands: Mapping[int, CommandPlan] = field(repr=False)

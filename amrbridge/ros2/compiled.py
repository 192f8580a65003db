"""CDR encoders compiled once from the message definitions in rosbags' typestore.

rosbags serializes a whole message object per call (~5–8 µs for an Odometry). What amrbridge publishes has a
fixed shape once the frame ids, joint names and covariances are known, so the bytes are too, except for a
few numbers. :class:`CompiledMessage` walks the type's field definitions (``typestore.fielddefs``) with the
CDR alignment rules over a template message, which gives every scalar's offset; the template is serialized
once by rosbags itself into a preallocated buffer, and :meth:`CompiledMessage.writer` generates a function
that writes only the changing fields, one ``struct.pack_into`` per run of adjacent fields.

The layout is checked against rosbags' own bytes at compile time (every scalar read back at its offset equals
the template's value, the walk ends where the serialization does), and tests/test_cdr_compiled.py asserts
byte equality with ``serialize_cdr`` over random values for every message the bridge publishes.

Pure: no I/O, no zenoh.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from typing import Any

from rosbags.interfaces import Nodetype

__all__ = ["CompiledMessage"]

# ROS 2 primitive → struct format (little-endian CDR; sizes are the alignments)
_PRIMITIVES = {
    "bool": "?", "byte": "B", "char": "B", "int8": "b", "uint8": "B", "int16": "h", "uint16": "H",
    "int32": "i", "uint32": "I", "int64": "q", "uint64": "Q", "float32": "f", "float64": "d",
}
_HEADER = b"\x00\x01\x00\x00"  # CDR little-endian encapsulation, options 0


def _align(pos: int, size: int) -> int:
    return (pos + size - 1) & -size


class CompiledMessage:
    """One message type with its variable-length parts fixed by ``template`` (a rosbags message object).

    ``buffer`` holds the template's CDR (header included); ``offsets`` maps every scalar's path
    (``"header.stamp.sec"``, ``"pose.covariance[7]"``, ``"position[2]"``, ``"transforms[0].transform.
    translation.x"``) to ``(struct format char, offset into buffer)``.
    """

    def __init__(self, store: Any, typename: str, template: Any) -> None:
        self.typename = typename
        self.buffer = bytearray(store.serialize_cdr(template, typename))
        if bytes(self.buffer[:4]) != _HEADER:  # pragma: no cover - rosbags writes little-endian by default
            raise ValueError(f"{typename}: expected little-endian CDR, got header {bytes(self.buffer[:4]).hex()}")
        self.offsets: dict[str, tuple[str, int]] = {}
        self._fielddefs = store.fielddefs
        end = self._walk(typename, template, 0, "")
        # the walk must account for every byte rosbags wrote (trailing padding aside)
        if not len(self.buffer) - 4 - 8 < end <= len(self.buffer) - 4:
            raise ValueError(f"{typename}: layout ends at {end}, rosbags wrote {len(self.buffer) - 4} bytes")
        self._check(template)

    # ------------------------------------------------------------------ layout from the field definitions
    def _walk(self, typename: str, msg: Any, pos: int, prefix: str) -> int:
        _consts, fields = self._fielddefs[typename]
        for name, desc in fields:
            pos = self._field(desc, getattr(msg, name), pos, f"{prefix}{name}")
        return pos

    def _field(self, desc: tuple[Any, Any], value: Any, pos: int, path: str) -> int:
        kind, rest = desc
        if kind is Nodetype.NAME:
            return self._walk(rest, value, pos, f"{path}.")
        if kind is Nodetype.BASE:
            base = rest[0]
            if base in ("string", "wstring"):
                if base == "wstring":  # pragma: no cover - nothing amrbridge publishes
                    raise ValueError(f"{path}: wstring is not supported")
                return _align(pos, 4) + 4 + len(value.encode()) + 1
            fmt = _PRIMITIVES[base]
            pos = _align(pos, struct.calcsize(fmt))
            self.offsets[path] = (fmt, 4 + pos)
            return pos + struct.calcsize(fmt)
        if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            sub, _bound = rest
            if kind is Nodetype.SEQUENCE:
                pos = _align(pos, 4) + 4  # uint32 length
            for i, item in enumerate(value):
                pos = self._field(sub, item, pos, f"{path}[{i}]")
            return pos
        raise ValueError(f"{path}: unsupported field kind {kind}")  # pragma: no cover

    def _check(self, template: Any) -> None:
        """Every scalar read back at its computed offset equals the template's value."""
        for path, (fmt, offset) in self.offsets.items():
            (got,) = struct.unpack_from("<" + fmt, self.buffer, offset)
            want = _value(template, path)
            if not (got == want or (isinstance(got, float) and math.isnan(got) and math.isnan(want))):
                raise ValueError(f"{self.typename}: {path} at {offset} reads {got!r}, the template has {want!r}")

    # ------------------------------------------------------------------ per-message writers
    def writer(self, paths: Sequence[str]) -> Callable[..., None]:
        """``write(*values)``: the fields ``paths`` (in this order) set in :attr:`buffer`, the rest unchanged.

        Adjacent fields (given in offset order) share one ``struct.pack_into``; the function is generated
        once, so a call is a handful of C calls."""
        runs: list[tuple[str, int, int]] = []  # (format, offset, count)
        end = -1
        for path in paths:
            fmt, offset = self.offsets[path]
            if runs and offset == end:
                f, o, n = runs[-1]
                runs[-1] = (f + fmt, o, n + 1)
            else:
                runs.append((fmt, offset, 1))
            end = offset + struct.calcsize(fmt)
        env: dict[str, Any] = {"buf": self.buffer}
        args = [f"v{i}" for i in range(len(paths))]
        lines, i = [], 0
        for k, (fmt, offset, n) in enumerate(runs):
            env[f"p{k}"] = struct.Struct("<" + fmt).pack_into
            lines.append(f"    p{k}(buf, {offset}, {', '.join(args[i:i + n])})")
            i += n
        src = f"def write({', '.join(args)}):\n" + ("\n".join(lines) or "    pass") + "\n"
        exec(compile(src, f"<cdr {self.typename}>", "exec"), env)  # noqa: S102 - generated from the layout above
        return env["write"]


def _value(msg: Any, path: str) -> Any:
    """The template's value at ``path`` (``a.b[3].c``)."""
    obj = msg
    for part in path.split("."):
        name, _, index = part.partition("[")
        obj = getattr(obj, name)
        if index:
            obj = obj[int(index[:-1])]
    return obj.item() if hasattr(obj, "item") else obj

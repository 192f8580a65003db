"""ROS 2 names (design.ros2.org "Topic and Service name mapping"): what a node name, a namespace and a topic
name may be, and how a relative topic resolves against the namespace.

Only what amrbridge needs: absolute (``/r1/odom``) and relative (``odom``) topic names; no ``~`` (private)
names and no ``{substitutions}``. A token is letters, digits and ``_``, not starting with a digit; tokens are
joined by single ``/``; no trailing ``/``. Pure: no I/O.
"""

from __future__ import annotations

import re

__all__ = ["check_namespace", "check_node_name", "check_topic", "resolve_topic"]

_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
_NODE_NAME = re.compile(_TOKEN)
_RELATIVE = re.compile(rf"{_TOKEN}(?:/{_TOKEN})*")
_RULE = "tokens of letters, digits and '_' (not starting with a digit) joined by single '/'"


def check_node_name(name: str) -> str | None:
    """Why ``name`` is not a ROS node name, or None."""
    if not _NODE_NAME.fullmatch(name):
        return f"{name!r} is not a ROS node name (letters, digits and '_', not starting with a digit)"
    return None


def check_namespace(namespace: str) -> str | None:
    """Why ``namespace`` is not a ROS namespace (``''`` or ``'/'`` is the root, else ``/a/b``), or None."""
    if namespace in ("", "/"):
        return None
    if not namespace.startswith("/") or not _RELATIVE.fullmatch(namespace[1:]):
        return f"{namespace!r} is not a ROS namespace (empty, or '/' followed by {_RULE})"
    return None


def check_topic(name: str) -> str | None:
    """Why ``name`` is not a topic name amrbridge accepts (absolute or relative), or None."""
    body = name[1:] if name.startswith("/") else name
    if not _RELATIVE.fullmatch(body):
        return f"{name!r} is not a ROS topic name ({_RULE}, optionally after a leading '/'; no '~' or '{{}}')"
    return None


def resolve_topic(name: str, namespace: str) -> str:
    """The fully qualified name: ``odom`` in ``/r1`` is ``/r1/odom``, ``/tf`` stays ``/tf``.

    Raises:
        ValueError: ``name`` or ``namespace`` is not valid (see :func:`check_topic`, :func:`check_namespace`).
    """
    why = check_topic(name) or check_namespace(namespace)
    if why:
        raise ValueError(why)
    if name.startswith("/"):
        return name
    return f"{namespace.rstrip('/')}/{name}"

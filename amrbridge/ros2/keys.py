"""rmw_zenoh's key expressions: where data is put, and the liveliness tokens that make up the ROS graph.

From rmw_zenoh's ``docs/design.md`` and ``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp`` (≥ 0.2.5 on Jazzy)::

    data     <domain>/<topic>/<dds type>/<type hash>
             0/r1/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_3cc9…
    node     @ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>
    endpoint @ros2_lv/<domain>/<zid>/<nid>/<eid>/<MP|MS|SS|SC>/<enclave>/<namespace>/<node>/<topic>/<dds type>/
             <type hash>/<qos>

In the data key the fully qualified topic loses its leading '/'. In a token every '/' of the enclave, the
namespace and the topic becomes '%' (a ROS name is one key chunk), so the root namespace is ``%`` and
``/r1/odom`` is ``%r1%odom``. ``zid`` is the Zenoh session id as zenoh prints it; ``nid`` and ``eid`` are ids
unique within the session.

The QoS chunk is ``REL:DUR:HIST,DEPTH:DL_S,DL_NS:LS_S,LS_NS:LIV,LEASE_S,LEASE_NS`` with rmw's enum numbers; an
empty field means rmw_zenoh's default (reliable, volatile, keep-last 42, infinite deadline / lifespan / lease,
automatic liveliness). We always write reliability, durability, history and depth, so a reader needs no
knowledge of those defaults (they changed between rmw_zenoh releases); deadline, lifespan and liveliness stay
empty (infinite / automatic), the only values rmw_zenoh supports.

Pure: no I/O, no zenoh.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = ["ADMIN_SPACE", "Durability", "EntityKind", "History", "Qos", "Reliability", "data_keyexpr",
           "dds_type_name", "endpoint_token", "mangle", "node_token"]

ADMIN_SPACE = "@ros2_lv"


class EntityKind(enum.Enum):
    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


class Reliability(enum.IntEnum):  # rmw_qos_reliability_policy_e
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(enum.IntEnum):  # rmw_qos_durability_policy_e
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(enum.IntEnum):  # rmw_qos_history_policy_e
    KEEP_LAST = 1
    KEEP_ALL = 2


@dataclass(frozen=True, slots=True)
class Qos:
    """The QoS an endpoint announces (only known values: an UNKNOWN policy would make rmw_zenoh drop it)."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 10

    def __post_init__(self) -> None:
        if self.depth < 1:
            raise ValueError(f"QoS depth must be >= 1, got {self.depth}")

    def keyexpr(self) -> str:
        """The token's QoS chunk, e.g. ``1:2:1,10:,:,:,,``."""
        return f"{int(self.reliability)}:{int(self.durability)}:{int(self.history)},{self.depth}:,:,:,,"


def dds_type_name(ros_type: str) -> str:
    """``nav_msgs/msg/Odometry`` → ``nav_msgs::msg::dds_::Odometry_`` (the CDR type name rmw_zenoh uses)."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    """A ROS name as one key chunk: '/' → '%'; the empty name (root namespace, no enclave) is ``%``."""
    return name.replace("/", "%") if name not in ("", "/") else "%"


def data_keyexpr(domain_id: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The key samples of ``topic`` (fully qualified, e.g. ``/r1/odom``) are put on."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


def node_token(domain_id: int, zid: str, node_id: int, namespace: str, node: str, enclave: str = "") -> str:
    """The liveliness token that announces a node."""
    return (f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{node_id}/{EntityKind.NODE.value}/{mangle(enclave)}/"
            f"{mangle(namespace)}/{node}")


def endpoint_token(domain_id: int, zid: str, node_id: int, entity_id: int, kind: EntityKind, namespace: str,
                   node: str, topic: str, ros_type: str, type_hash: str, qos: Qos, enclave: str = "") -> str:
    """The liveliness token that announces a publisher (MP) or subscription (MS) of ``topic`` (fully
    qualified)."""
    if kind is EntityKind.NODE:
        raise ValueError("a node's token has no topic: use node_token")
    return (f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{entity_id}/{kind.value}/{mangle(enclave)}/"
            f"{mangle(namespace)}/{node}/{mangle(topic)}/{dds_type_name(ros_type)}/{type_hash}/{qos.keyexpr()}")

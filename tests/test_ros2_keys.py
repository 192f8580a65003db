"""rmw_zenoh's key expressions and liveliness tokens, and the ROS names they are built from.

Expected strings come from rmw_zenoh's docs/design.md (its examples, written out here) and from the rules of
liveliness_utils.cpp re-applied by hand in the tests, not from the code under test."""

from __future__ import annotations

import subprocess
import sys

import pytest

from amrbridge.ros2.keys import (
    Durability,
    EntityKind,
    History,
    Qos,
    Reliability,
    data_keyexpr,
    dds_type_name,
    endpoint_token,
    mangle,
    node_token,
)
from amrbridge.ros2.names import check_namespace, check_node_name, check_topic, resolve_topic

STRING = "std_msgs/msg/String"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ZID = "aac3178e146ba6f1fc6e6a4085e77f21"


def test_data_keys_of_the_design_doc():
    assert data_keyexpr(0, "/chatter", STRING, STRING_HASH) == \
        "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    assert data_keyexpr(0, resolve_topic("chatter", "/robot1"), STRING, STRING_HASH) == \
        "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    assert data_keyexpr(2, "/a/b/c", "nav_msgs/msg/Odometry", "RIHS01_x") == \
        "2/a/b/c/nav_msgs::msg::dds_::Odometry_/RIHS01_x"


def test_dds_type_names():
    assert dds_type_name("nav_msgs/msg/Odometry") == "nav_msgs::msg::dds_::Odometry_"
    assert dds_type_name("tf2_msgs/msg/TFMessage") == "tf2_msgs::msg::dds_::TFMessage_"


def test_node_token_of_the_design_doc():
    assert node_token(2, ZID, 0, "", "listener") == f"@ros2_lv/2/{ZID}/0/0/NN/%/%/listener"
    assert node_token(2, ZID, 0, "/", "listener", enclave="/") == f"@ros2_lv/2/{ZID}/0/0/NN/%/%/listener"
    assert node_token(0, ZID, 3, "/r1/base", "amrbridge") == f"@ros2_lv/0/{ZID}/3/3/NN/%/%r1%base/amrbridge"


def test_endpoint_token_of_the_design_doc():
    """The design doc's listener subscription, up to the QoS chunk (which we write in full, see below)."""
    tok = endpoint_token(2, ZID, 0, 10, EntityKind.SUBSCRIPTION, "", "listener", "/chatter", STRING, STRING_HASH,
                         Qos())
    prefix, qos = tok.rsplit("/", 1)
    assert prefix == f"@ros2_lv/2/{ZID}/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert qos == "1:2:1,10:,:,:,,"


def test_endpoint_token_in_a_namespace():
    tok = endpoint_token(0, ZID, 0, 4, EntityKind.PUBLISHER, "/r1", "amrbridge", resolve_topic("odom", "/r1"),
                         "nav_msgs/msg/Odometry", "RIHS01_h", Qos(depth=5))
    assert tok == (f"@ros2_lv/0/{ZID}/0/4/MP/%/%r1/amrbridge/%r1%odom/nav_msgs::msg::dds_::Odometry_/RIHS01_h/"
                   "1:2:1,5:,:,:,,")
    # an absolute topic ignores the namespace; the node's namespace stays in its chunk
    tok = endpoint_token(0, ZID, 0, 5, EntityKind.PUBLISHER, "/r1", "amrbridge", resolve_topic("/tf", "/r1"),
                         "tf2_msgs/msg/TFMessage", "RIHS01_h", Qos())
    assert "/%r1/amrbridge/%tf/" in tok
    with pytest.raises(ValueError):
        endpoint_token(0, ZID, 0, 1, EntityKind.NODE, "", "n", "/t", STRING, STRING_HASH, Qos())


def _parse_qos(chunk: str) -> dict:
    """rmw_zenoh's keyexpr_to_qos, re-written: 6 ':' parts; history, deadline, lifespan with ',' sub-parts,
    liveliness with 3; an empty field is rmw_zenoh's default."""
    parts = chunk.split(":")
    assert len(parts) == 6
    hist, dl, ls, lv = (p.split(",") for p in parts[2:6])
    assert (len(hist), len(dl), len(ls), len(lv)) == (2, 2, 2, 3)
    return {"reliability": parts[0], "durability": parts[1], "history": hist[0], "depth": hist[1],
            "deadline": dl, "lifespan": ls, "liveliness": lv}


def test_qos_chunk_is_explicit_and_known():
    q = _parse_qos(Qos(depth=100).keyexpr())
    # rmw's enums: RELIABLE = 1, VOLATILE = 2, KEEP_LAST = 1 (UNKNOWN would be 3: never written)
    assert (q["reliability"], q["durability"], q["history"], q["depth"]) == ("1", "2", "1", "100")
    assert q["deadline"] == q["lifespan"] == ["", ""] and q["liveliness"] == ["", "", ""]  # infinite, automatic
    q = _parse_qos(Qos(Reliability.BEST_EFFORT, Durability.TRANSIENT_LOCAL, History.KEEP_ALL, 1).keyexpr())
    assert (q["reliability"], q["durability"], q["history"], q["depth"]) == ("2", "1", "2", "1")
    with pytest.raises(ValueError):
        Qos(depth=0)


def test_mangle():
    assert mangle("") == mangle("/") == "%"
    assert mangle("/r1/odom") == "%r1%odom"


@pytest.mark.parametrize("name, ns, fq", [("odom", "", "/odom"), ("odom", "/", "/odom"), ("odom", "/r1", "/r1/odom"),
                                          ("a/b", "/r1/x", "/r1/x/a/b"), ("/tf", "/r1", "/tf")])
def test_resolve_topic(name, ns, fq):
    assert resolve_topic(name, ns) == fq


@pytest.mark.parametrize("name", ["", "/", "odom/", "//odom", "a//b", "~/odom", "{node}/odom", "1odom", "od om",
                                  "odöm", "a/1b"])
def test_bad_topic_names(name):
    assert check_topic(name) is not None
    with pytest.raises(ValueError):
        resolve_topic(name, "")


@pytest.mark.parametrize("ns", ["r1", "/r1/", "//r1", "/1r", "/r 1", "/r1//x"])
def test_bad_namespaces(ns):
    assert check_namespace(ns) is not None


@pytest.mark.parametrize("name, ok", [("amrbridge", True), ("_n2", True), ("", False), ("2n", False),
                                      ("a/b", False), ("a-b", False)])
def test_node_names(name, ok):
    assert (check_node_name(name) is None) is ok


def test_pure_modules_load_no_zenoh():
    code = ("import sys; import amrbridge.ros2.keys, amrbridge.ros2.names, amrbridge.ros2.type_hash, "
            "amrbridge.ros2.attachment, amrbridge.ros2.cdr, amrbridge.ros2.config; "
            "print('zenoh' in sys.modules, 'asyncio' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]

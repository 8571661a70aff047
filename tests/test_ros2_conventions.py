"""rmw_zenoh conventions (services/ros2/conventions.py) against the design document and against an
independent implementation of them, zenoh-ros2-sdk (its key, token, QoS, attachment and hash code)."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from zenoh_ros2_sdk import keyexpr as sdk_keys
from zenoh_ros2_sdk import qos as sdk_qos
from zenoh_ros2_sdk import utils as sdk_utils
from zenoh_ros2_sdk.attachment import Attachment as SdkAttachment
from zenoh_ros2_sdk.entity import EndpointEntity, NodeEntity
from zenoh_ros2_sdk.entity import EntityKind as SdkKind
from zenoh_ros2_sdk.message_registry import MessageRegistry

from services.ros2.conventions import (
    ATTACHMENT_LENGTH,
    Attachment,
    BridgeConfig,
    ConventionError,
    Durability,
    Endpoint,
    EntityKind,
    History,
    Node,
    Qos,
    Reliability,
    Topics,
    dds_type_name,
    demangle,
    mangle,
    qualify,
    ros_type_name,
    split_topic_key,
    topic_key,
    topic_selector,
)
from services.ros2.messages import ROS_TYPES, RosTypes

MSG_DIR = Path(__file__).resolve().parents[1] / "services" / "ros2" / "msg"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"  # design.md example


def test_data_keys_match_the_design_document_examples() -> None:
    assert topic_key(0, qualify("/", "chatter"), "std_msgs/msg/String", STRING_HASH) == (
        "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH)
    assert topic_key(0, qualify("/robot1", "chatter"), "std_msgs/msg/String", STRING_HASH) == (
        "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH)
    assert RosTypes("jazzy").store.hash_rihs01("std_msgs/msg/String") == STRING_HASH


def test_liveliness_tokens_match_the_design_document_examples() -> None:
    node = Node(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener")
    assert node.token() == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    sub = Endpoint(node, 10, EntityKind.SUBSCRIPTION, "/chatter", "std_msgs/msg/String", STRING_HASH, Qos())
    assert sub.token() == ("@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
                           f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,10:,:,:,,")
    pub = Endpoint(Node(2, "8b20917502ee955ac4476e0266340d5c", 0, "talker"), 10, EntityKind.PUBLISHER,
                   "/chatter", "std_msgs/msg/String", STRING_HASH, Qos(depth=7))
    assert pub.token() == ("@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
                           f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")


@pytest.mark.parametrize("namespace", ["/", "/robot1", "/fleet/robot_2"])
@pytest.mark.parametrize("topic", ["scan", "/scan", "artrack/tracks", "/abs/odom"])
@pytest.mark.parametrize("kind", [EntityKind.PUBLISHER, EntityKind.SUBSCRIPTION])
def test_tokens_and_keys_equal_zenoh_ros2_sdk(namespace: str, topic: str, kind: EntityKind) -> None:
    zid, ros_type, h = "0123456789abcdef0123456789abcdef", "sensor_msgs/msg/LaserScan", "RIHS01_" + "ab" * 32
    node = Node(7, zid, 3, "artrack", namespace)
    ep = Endpoint(node, 12, kind, qualify(namespace, topic), ros_type, h, Qos())
    sdk_node = NodeEntity(domain_id=7, session_id=zid, node_id=3, node_name="artrack", namespace=namespace)
    sdk_ep = EndpointEntity(node=sdk_node, entity_id=12, kind=SdkKind(kind.value), name=ep.fqn,
                            dds_type_name=sdk_utils.ros2_to_dds_type(ros_type), type_hash=h,
                            qos=sdk_qos.QosProfile().encode())
    assert node.token() == sdk_keys.node_liveliness_keyexpr(sdk_node)
    assert ep.token() == sdk_keys.endpoint_liveliness_keyexpr(sdk_ep)
    assert ep.key() == sdk_keys.topic_keyexpr(7, ep.fqn, sdk_utils.ros2_to_dds_type(ros_type), h)


@pytest.mark.parametrize("rel", list(Reliability))
@pytest.mark.parametrize("dur", list(Durability))
@pytest.mark.parametrize("hist,depth", [(History.KEEP_LAST, 10), (History.KEEP_LAST, 1), (History.KEEP_LAST, 5),
                                        (History.KEEP_ALL, 0)])
def test_qos_encoding_equals_zenoh_ros2_sdk(rel: Reliability, dur: Durability, hist: History, depth: int) -> None:
    ours = Qos(rel, dur, hist, depth)
    theirs = sdk_qos.QosProfile(reliability=sdk_qos.QosReliability(rel.value),
                                durability=sdk_qos.QosDurability(dur.value),
                                history_kind=sdk_qos.QosHistoryKind(hist.value), history_depth=depth)
    assert ours.to_keyexpr() == theirs.encode()
    assert Qos.from_keyexpr(ours.to_keyexpr()) == ours


def test_default_qos_is_rmw_default() -> None:
    assert Qos().to_keyexpr() == "::,10:,:,:,,"
    assert Qos(Reliability.BEST_EFFORT, depth=5).to_keyexpr() == "2::,5:,:,:,,"


@settings(max_examples=200, deadline=None)
@given(seq=st.integers(0, 2**63 - 1), ts=st.integers(0, 2**63 - 1), gid=st.binary(min_size=16, max_size=16))
def test_attachment_bytes_equal_zenoh_ros2_sdk(seq: int, ts: int, gid: bytes) -> None:
    ours = Attachment(seq, ts, gid).encode()
    assert len(ours) == ATTACHMENT_LENGTH == 33
    assert ours == SdkAttachment(sequence_id=seq, timestamp_ns=ts, gid=gid).to_bytes()
    assert ours == struct.pack("<q", seq) + struct.pack("<q", ts) + bytes([16]) + gid
    back = Attachment.decode(ours)
    assert (back.sequence_number, back.source_timestamp_ns, back.gid) == (seq, ts, gid)


@pytest.mark.parametrize("data", [None, b"", b"\x00" * 16, b"\x00" * 32,
                                  struct.pack("<qqB", 1, 2, 8) + b"\x00" * 16])
def test_missing_short_or_malformed_attachment_is_refused(data: bytes | None) -> None:
    with pytest.raises(ConventionError):
        Attachment.decode(data)


@pytest.mark.parametrize("ros_type", ROS_TYPES)
def test_type_hashes_equal_zenoh_ros2_sdk_from_local_msg_files(ros_type: str) -> None:
    """Two implementations of REP-2016 (rosbags from its type store, the SDK from our .msg folder)."""
    registry = MessageRegistry(str(MSG_DIR))
    path = registry.get_msg_file_path(ros_type)
    assert path is not None and path.is_relative_to(MSG_DIR), f"{ros_type} missing from {MSG_DIR}"
    text = path.read_text()
    deps = sdk_utils.load_dependencies_recursive(ros_type, text, registry)
    for dep in deps:
        assert registry.get_msg_file_path(dep).is_relative_to(MSG_DIR)  # type: ignore[union-attr]
    theirs = sdk_utils.get_type_hash(ros_type, text, deps)
    ours = RosTypes("jazzy").type_hash(ros_type)
    assert ours == theirs
    assert ours.startswith("RIHS01_") and len(ours) == 7 + 64


def test_humble_has_no_type_hashes() -> None:
    assert RosTypes("humble").type_hash("sensor_msgs/msg/LaserScan") == "TypeHashNotSupported"


def test_type_names_names_and_selectors() -> None:
    for ros_type in ROS_TYPES:
        assert dds_type_name(ros_type) == sdk_utils.ros2_to_dds_type(ros_type)
        assert ros_type_name(dds_type_name(ros_type)) == ros_type
    assert mangle("/") == "%" and mangle("/a/b") == "%a%b" and demangle("%a%b") == "/a/b"
    assert qualify("/", "scan") == "/scan" and qualify("robot1/", "scan") == "/robot1/scan"
    assert qualify("/robot1", "/scan") == "/scan"
    key = topic_key(3, "/robot1/scan", "sensor_msgs/msg/LaserScan", "RIHS01_x")
    assert split_topic_key(key, 3, "/robot1/scan") == ("sensor_msgs::msg::dds_::LaserScan_", "RIHS01_x")
    assert topic_selector(3, "/robot1/scan") == "3/robot1/scan/*/*"
    with pytest.raises(ConventionError):
        split_topic_key("3/robot1/scan/extra/T/H", 3, "/robot1/scan")
    for bad in ("", "/", "2scan", "scan topic", "~/private", "a//b!"):
        with pytest.raises(ConventionError):
            qualify("/", bad)


def test_config_defaults_match_stock_rmw_zenoh_and_reject_bad_values() -> None:
    c = BridgeConfig()
    assert (c.domain_id, c.namespace, c.distro, c.qos) == (0, "/", "jazzy", Qos())
    assert c.fqn(c.topics.scan_in) == "/scan" and c.fqn(c.topics.odom_in) == "/odom"
    assert c.fqn(c.topics.markers_out) == "/artrack/tracks"
    with pytest.raises(ConventionError):
        BridgeConfig(domain_id=-1)
    with pytest.raises(ConventionError):
        BridgeConfig(node_name="art-rack")
    with pytest.raises(ConventionError):
        BridgeConfig(topics=Topics(scan_in="bad topic"))


def test_gids_are_16_bytes_and_distinct_per_entity() -> None:
    node = Node(0, "ab" * 16, 0, "artrack")
    gids = {Endpoint(node, i, EntityKind.PUBLISHER, "/t", "std_msgs/msg/String", STRING_HASH, Qos()).gid()
            for i in range(50)}
    assert len(gids) == 50 and all(len(g) == 16 for g in gids)

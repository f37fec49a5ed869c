"""service/ros2.py against rmw_zenoh's design document (docs/design.md of ros2/rmw_zenoh),
point by point, with the document's own examples quoted; the QoS text against
rmw_zenoh_cpp's `qos_to_keyexpr` (liveliness_utils.cpp) and its defaults (qos.cpp)."""

from __future__ import annotations

import struct

import pytest
import xxhash
import zenoh

from service import ros2
from service import ros_types as rt

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

STRING = "std_msgs/msg/String"
HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


# -- "Topic and Service name mapping to Zenoh key expressions" ---------------------------------
def test_topic_key_expression():
    # "The format of key expressions for topics and services is:
    #  <domain_id>/<fully_qualified_name>/<type_name>/<type_hash>"
    # "* `chatter` topic (with `ROS_DOMAIN_ID=0` by default):
    #  0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c74...6b1a18"
    assert ros2.data_keyexpr(0, "/chatter", STRING) == f"0/chatter/std_msgs::msg::dds_::String_/{HASH}"
    # "* `chatter` topic, using `/robot1` as a namespace:
    #  0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c74...6b1a18"
    assert ros2.data_keyexpr(0, "/robot1/chatter", STRING) == (
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{HASH}")
    # "<type_name> - The topic or service type name, as declared in DDS (e.g.:
    #  `std_msgs::msg::dds_::String_`)"; the service example's type:
    #  "2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/RIHS01_e118de6b..."
    assert ros2.dds_type_name("example_interfaces/srv/AddTwoInts") == (
        "example_interfaces::srv::dds_::AddTwoInts_")
    # "<type_hash> - the topic or service type hash, as defined in REP-2016"
    assert rt.type_hash(STRING) == HASH
    # "<domain_id> - The value of the ROS_DOMAIN_ID": a different domain never matches
    assert ros2.data_keyexpr(2, "/chatter", STRING).startswith("2/chatter/")


# -- "Graph Cache": liveliness tokens -------------------------------------------------------------
LISTENER = ros2.Node(domain=2, session_id="aac3178e146ba6f1fc6e6a4085e77f21", node_id=0,
                     namespace="", name="listener")
TALKER = ros2.Node(domain=2, session_id="8b20917502ee955ac4476e0266340d5c", node_id=0,
                   namespace="", name="talker")


def test_node_token():
    # "@ros2_lv/<domain_id>/<session_id>/<node_id>/<node_id>/<entity_kind>/<mangled_enclave>/
    #  <mangled_namespace>/<node_name>"
    # "* `listener` node: @ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    assert LISTENER.token() == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"


def test_subscription_and_publisher_tokens():
    # "<...>/<entity_id>/<entity_kind>/<mangled_enclave>/<mangled_namespace>/<node_name>/
    #  <mangled_qualified_name>/<type_name>/<type_hash>/<qos>"
    # "* `listener` node's subscription on `chatter` topic:
    #  @ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/
    #  std_msgs::msg::dds_::String_/RIHS01_df66...1a18/::,10:,:,:,,"
    assert LISTENER.entity_token(10, ros2.SUBSCRIPTION, "/chatter", STRING, ros2.QoS(depth=10)) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
        f"std_msgs::msg::dds_::String_/{HASH}/::,10:,:,:,,")
    # "* `talker` node's publisher on `chatter` topic: ...0/10/MP/%/%/talker/%chatter/...::,7:,:,:,,"
    assert TALKER.entity_token(10, ros2.PUBLISHER, "/chatter", STRING, ros2.QoS(depth=7)) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        f"std_msgs::msg::dds_::String_/{HASH}/::,7:,:,:,,")


def test_mangling():
    # "A mangled name is the name with each `/` characters replaced by `%`"
    assert ros2.mangle("/robot1/chatter") == "%robot1%chatter"
    # "<mangled_enclave> - The mangled SROS enclave name (just `%` if not set)"
    # "<mangled_namespace> - The mangled namespace (just `%` if not set)"
    node = ros2.Node(0, "ab", 3, "/lab/snake", "hrm_estimator")
    parts = node.token().split("/")
    assert parts[6:9] == ["%", "%lab%snake", "hrm_estimator"]
    assert ros2.Node(0, "ab", 3, "", "n", enclave="/secure").token().split("/")[6] == "%secure"
    # the service's own names: the namespace as RosTopics normalises it
    ns = rt.RosTopics("lab/snake/").namespace
    assert ros2.Node(0, "ab", 0, ns, "n").token().split("/")[7] == "%lab%snake"


def test_entity_kinds():
    # "`NN` for a node, `MP` for a message publisher, `MS` for a message subscription"
    assert (ros2.NODE, ros2.PUBLISHER, ros2.SUBSCRIPTION) == ("NN", "MP", "MS")


def test_admin_space_is_hermetic():
    # "`@ros2_lv` - A constant prefix marking a Zenoh hermetic namespace (i.e. `*` or `**`
    #  never match this perfix chunk)": a real session shows the token to @ros2_lv/** only
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    with zenoh.open(conf) as s:
        tok = s.liveliness().declare_token(LISTENER.token())
        try:
            ros = [str(r.ok.key_expr) for r in s.liveliness().get("@ros2_lv/**", timeout=1.0) if r.ok]
            anything = [str(r.ok.key_expr) for r in s.liveliness().get("**", timeout=1.0) if r.ok]
        finally:
            tok.undeclare()
    assert ros == [LISTENER.token()]
    assert anything == []


# -- "Publishers": the attachment -----------------------------------------------------------------
def test_attachment_layout():
    # "an attachment containing a sequence number, a source timestamp and publisher GID.
    #  * 8 bytes for the sequence number (int64_t), encoded as a little-endian
    #  * 8 bytes for the timestamp (number of ns since UNIX EPOCH as int64_t), little-endian
    #  * 1 byte for the length of the publisher GID (currently always 16)
    #  * 16 bytes for the publisher GID (array of 16 int8_t)"
    gid = bytes(range(100, 116))
    att = ros2.attachment(258, 1_765_000_000_123_456_789, gid)
    assert len(att) == 8 + 8 + 1 + 16
    assert att[:8] == (258).to_bytes(8, "little")
    assert att[8:16] == (1_765_000_000_123_456_789).to_bytes(8, "little")
    assert att[16] == 16 and att[17:] == gid
    assert ros2.parse_attachment(att) == (258, 1_765_000_000_123_456_789, gid)
    assert struct.unpack("<qq", att[:16]) == (258, 1_765_000_000_123_456_789)
    for bad in (b"", att[:16], att[:-1], att + b"\x00"):
        with pytest.raises(ValueError):
            ros2.parse_attachment(bad)


def test_gid_is_the_xxh3_128_of_the_token():
    # rmw_zenoh_cpp (liveliness_utils.cpp): simplified_XXH3_128bits of the liveliness key
    # expression, low64 then high64 memcpy'd (little-endian)
    token = LISTENER.token()
    g = ros2.gid(token)
    canonical = xxhash.xxh3_128_digest(token.encode())  # big-endian: high64, low64
    assert g == canonical[8:][::-1] + canonical[:8][::-1]
    assert ros2.gid(TALKER.token()) != g


# -- "Quality of Service": qos_to_keyexpr ---------------------------------------------------------
def test_qos_text():
    # rmw_zenoh's defaults (qos.cpp): KEEP_LAST, depth 42, RELIABLE, VOLATILE, infinite
    # deadline and lifespan, AUTOMATIC liveliness, infinite lease: every field left empty
    assert ros2.qos_keyexpr(ros2.QoS()) == "::,:,:,:,,"
    # the document's examples: depth 10 and 7, the rest default
    assert ros2.qos_keyexpr(ros2.QoS(depth=10)) == "::,10:,:,:,,"
    # non-default fields: best effort (2), transient local (1), keep all (2), durations
    q = ros2.QoS(reliability=ros2.BEST_EFFORT, durability=ros2.TRANSIENT_LOCAL, history=ros2.KEEP_ALL,
                 depth=5, deadline=(1, 500), lifespan=(0, 7), lease=(3, 0))
    assert ros2.qos_keyexpr(q) == "2:1:2,5:1,500:0,7:,3,0"
    # six ':' fields, the history, deadline, lifespan and liveliness ones split by ','
    fields = ros2.qos_keyexpr(q).split(":")
    assert len(fields) == 6 and [len(f.split(",")) for f in fields[2:]] == [2, 2, 2, 3]
    # the service's topics: rclcpp's default profile
    assert ros2.qos_keyexpr(ros2.TOPIC_QOS) == "::,10:,:,:,,"

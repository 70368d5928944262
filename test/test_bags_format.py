"""Bag format: rosbag2 layout, complete ros2msg schemas, readable by rosbags and by mcap + mcap-ros2-support."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml
from bag_fixtures import flight_bag, mcap_file
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from spiral_avoid.bags.reader import read_bag
from spiral_avoid.bags.schemas import DELIMITER, definition_hash, message_definition, schema_mismatch, type_hash
from spiral_avoid.bags.writer import BagWriter
from spiral_avoid.nodes import topics

IMU_HASH = "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b"
"""sensor_msgs/msg/Imu on ROS 2 Jazzy (as rclpy's discovery reports it)."""


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    path = tmp_path_factory.mktemp("format") / "flight"
    log = flight_bag(path)
    return path, log


def test_definition_is_complete_in_rosbag2_layout() -> None:
    text = message_definition("sensor_msgs/msg/Imu")
    assert text.startswith("# This is a message to hold data from an IMU")  # the installed Imu.msg, as is
    sections = [s.split("\n", 1)[0] for s in text.split(f"\n{DELIMITER}\n")[1:]]
    # every dependency once, depth first in sorted order, named as the .msg files reference them
    assert sections == ["MSG: geometry_msgs/Quaternion", "MSG: geometry_msgs/Vector3", "MSG: std_msgs/Header",
                        "MSG: builtin_interfaces/Time"]
    assert type_hash("sensor_msgs/msg/Imu") == IMU_HASH
    assert definition_hash("sensor_msgs/msg/Imu", text) == IMU_HASH


def test_schema_mismatch_is_detected_by_field_layout() -> None:
    vec = "geometry_msgs/msg/Vector3Stamped"
    store = get_typestore(Stores.ROS2_JAZZY)
    without_comments, _ = store.generate_msgdef(vec, ros_version=2)
    assert schema_mismatch(vec, without_comments) is None
    assert schema_mismatch(vec, message_definition(vec)) is None
    other = message_definition("geometry_msgs/msg/PointStamped")  # same layout, other field name
    assert "other fields" in str(schema_mismatch(vec, other))
    assert "does not parse" in str(schema_mismatch(vec, "float64 x\nnot a ] definition"))


def test_flight_bag_layout(flight: tuple[Path, Any]) -> None:
    path, _ = flight
    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap" and meta["ros_distro"] == "jazzy"
    assert meta["relative_file_paths"] == [mcap_file(path).name] == ["flight_0.mcap"]
    bag = read_bag(path)
    assert not bag.damaged and bag.problems == []
    per_topic = sum(t["message_count"] for t in meta["topics_with_message_count"])
    assert meta["message_count"] == len(bag.messages) == per_topic
    by_name = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    for t in (topics.CAMERA_BEARING, topics.ATTITUDE, topics.VELOCITY, topics.SETPOINT, topics.DECISION,
              topics.REFERENCE, topics.MODE, topics.ENCOUNTER, topics.TRUTH_RANGE, topics.CLOCK):
        tm = by_name[t.root_name]["topic_metadata"]
        assert tm["type"] == t.type_name and tm["serialization_format"] == "cdr"
        assert tm["type_description_hash"] == type_hash(t.type_name)
        qos = tm["offered_qos_profiles"][0]
        assert qos["durability"] == ("transient_local" if t.latched else "volatile")
        assert by_name[t.root_name]["message_count"] == bag.topics[t.root_name].count > 0
    enc = bag.custom_data["encounter.json"]
    assert '"seed": 107' in enc and bag.custom_data["encounter.kind"] == "collision"
    # log time = header stamp (sim time) for every stamped message
    for m in bag.on(topics.ATTITUDE.root_name)[:50]:
        st = bag.decode(m).header.stamp
        assert m.log_time_ns == st.sec * 1_000_000_000 + st.nanosec


def test_rosbags_reads_every_message(flight: tuple[Path, Any]) -> None:
    path, _ = flight
    bag = read_bag(path)
    counts: dict[str, int] = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {k: v.msgtype for k, v in bag.topics.items()}
        for conn, _, raw in reader.messages():
            msg: Any = reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == topics.ATTITUDE.root_name and counts[conn.topic] == 100:
                ours = bag.decode(bag.on(topics.ATTITUDE.root_name)[99])
                assert (msg.orientation.x, msg.orientation.w) == (ours.orientation.x, ours.orientation.w)
                assert msg.header.stamp.sec == ours.header.stamp.sec
    assert counts == bag.counts()


def test_mcap_ros2_decodes_every_message(flight: tuple[Path, Any]) -> None:
    path, _ = flight
    bag = read_bag(path)
    with mcap_file(path).open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        assert header.profile == "ros2"
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(bag.messages)
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg" and "/msg/" in schema.name
        for ch in summary.channels.values():
            assert ch.message_encoding == "cdr"
            assert set(ch.metadata) == {"offered_qos_profiles", "topic_type_hash"}
        n = 0
        decision = None
        for _, channel, _, decoded in reader.iter_decoded_messages():
            n += 1
            if channel.topic == topics.DECISION.root_name:
                decision = decoded
        assert n == len(bag.messages)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert decision is not None and "colatitude above/static" in decision.message
    assert yaml.safe_load(metadata["rosbag2"]["serialized_metadata"])["message_count"] == n
    assert '"seed": 107' in metadata["spiral_avoid.encounter"]["json"]


def test_writer_is_deterministic(tmp_path: Path) -> None:
    from std_msgs.msg import String

    for parent in ("a", "b"):
        with BagWriter(tmp_path / parent / "same", custom_data={"k": "v"}) as w:
            w.add_topic("/x", "std_msgs/msg/String")
            for i in range(2000):
                w.write_msg("/x", String(data=f"message {i}"), i * 1_000_000)
    for name in ("same_0.mcap", "metadata.yaml"):
        assert (tmp_path / "a" / "same" / name).read_bytes() == (tmp_path / "b" / "same" / name).read_bytes()

"""Small bags for the bag tests, made at test time (no binaries in the repository).

* :func:`flight_bag`: a seeded encounter flown in-process and recorded by our writer.
* :func:`jazzy_style_bag`: the same data written the way ``ros2 bag record -s mcap`` on a ROS 2
  Jazzy machine writes it (``mcap`` library directly, libmcap-like header, rosbag2's default
  options: no compression, no chunk CRCs, 768 KiB chunks; schemas as the rosbags typestore
  generates them, i.e. without comments; channel metadata ``offered_qos_profiles`` and
  ``topic_type_hash``; a ``rosbag2`` metadata record; wall-clock log and header times; sequence
  numbers; extra topics; its own ``metadata.yaml`` or none).
* bad bags: empty, truncated, corrupted chunk, wrong type, wrong schema, not an MCAP file.

Importing this module isolates the test process like ``node_harness`` does (localhost discovery,
a ROS domain derived from the pid).
"""

from __future__ import annotations

import os
import shutil
import struct
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.pop("ROS_LOCALHOST_ONLY", None)
os.environ["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 100)

import yaml
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rclpy.serialization import deserialize_message

from spiral_avoid.bags.flight import record_encounter
from spiral_avoid.bags.reader import Bag, read_bag
from spiral_avoid.bags.schemas import msg_class, serialize, typestore
from spiral_avoid.bags.writer import default_qos, qos_yaml
from spiral_avoid.core.params import load_params
from spiral_avoid.sim.encounters import Encounter, EncounterConfig, generate_encounter

ROOT = Path(__file__).resolve().parents[1]
SEED = 107
"""collision encounter 107: decision above/static | outside, k_d = 44, k_s = 132 in-process."""
EPOCH_NS = 1_760_000_000_000_000_000
"""Wall-clock origin of the Jazzy-style bag (Oct 2025), ns."""
INPUT_TOPICS = ("/camera/bearing", "/vehicle/attitude", "/vehicle/velocity")


def child_env(domain_id: int | None = None) -> dict[str, str]:
    """Environment for child processes: this package importable, isolated ROS domain."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *[p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]])
    env["PYTHONUNBUFFERED"] = "1"
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    return env


def encounter(seed: int = SEED, kind: str = "collision") -> Encounter:
    """The seeded encounter with the project's parameters."""
    return generate_encounter(kind, seed, EncounterConfig.from_params(load_params()["quadrotor_sim"]))


def flight_bag(out: Path, *, seed: int = SEED, duration_s: float | None = None) -> Any:
    """Record the seeded collision encounter in-process into ``out``; returns the FlightLog."""
    return record_encounter(encounter(seed), out, duration_s=duration_s)


def mcap_file(bag_dir: Path) -> Path:
    """The single ``.mcap`` file of a bag directory."""
    files = sorted(bag_dir.glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


def _restamp(msgtype: str, data: bytes, shift_ns: int) -> bytes:
    if msgtype.startswith("spiral_avoid/"):
        return data  # the bag-only records (msg_defs/) carry no header
    cls = msg_class(msgtype)
    msg = deserialize_message(data, cls)
    header = getattr(msg, "header", None)
    if header is not None:
        ns = header.stamp.sec * 1_000_000_000 + header.stamp.nanosec + shift_ns
        header.stamp.sec, header.stamp.nanosec = ns // 1_000_000_000, ns % 1_000_000_000
    return serialize(msg)


def jazzy_style_bag(
    src: Bag,
    out: Path,
    *,
    rename: Mapping[str, str] | None = None,
    drop: Iterable[str] = (),
    types: Mapping[str, str] | None = None,
    definitions: Mapping[str, str] | None = None,
    with_metadata: bool = True,
    epoch_ns: int = EPOCH_NS,
) -> Path:
    """Rewrite ``src`` as a Jazzy ``ros2 bag record`` would have written it; returns the bag dir (or file).

    ``rename`` maps topics to new names, ``drop`` removes topics, ``types``/``definitions`` override
    a topic's schema name / text (for wrong-type and wrong-schema bags). Without ``with_metadata``
    ``out`` is a bare ``.mcap`` file path.
    """
    rename = dict(rename or {})
    types = dict(types or {})
    definitions = dict(definitions or {})
    drop = set(drop)
    if with_metadata:
        out.mkdir(parents=True)
        path = out / f"{out.name}_0.mcap"
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        path = out
    store = typestore()
    stream = path.open("wb")
    w = McapWriter(stream, chunk_size=768 * 1024, compression=CompressionType.NONE, enable_crcs=False)
    w.start(profile="ros2", library="libmcap 1.4.0")
    schema_ids: dict[str, int] = {}
    channels: dict[str, int] = {}
    counts: dict[str, int] = {}
    meta_topics: list[dict[str, Any]] = []
    # Extra topics a real robot bag carries.
    extra = {"/rosout": "rcl_interfaces/msg/Log", "/imu/raw": "sensor_msgs/msg/Imu"}
    names = [t for t in src.topics if t not in drop] + list(extra)
    for topic in sorted(names, reverse=True):  # another channel order than ours
        msgtype = extra.get(topic) or types.get(topic) or src.topics[topic].msgtype
        if msgtype not in schema_ids:
            text = definitions.get(topic) or store.generate_msgdef(msgtype, ros_version=2)[0]
            schema_ids[msgtype] = w.register_schema(msgtype, "ros2msg", text.encode())
        elif topic in definitions:
            schema_ids[msgtype + topic] = w.register_schema(msgtype, "ros2msg", definitions[topic].encode())
        name = rename.get(topic, topic)
        qos = [default_qos(durability="transient_local" if topic in ("/sim/encounter", "/avoidance/decision",
                                                                     "/avoidance/reference", "/supervisor/mode")
                           else "volatile", depth=0)]
        th = str(store.hash_rihs01(msgtype))
        sid = schema_ids.get(msgtype + topic, schema_ids[msgtype])
        channels[topic] = w.register_channel(name, "cdr", sid, {"offered_qos_profiles": qos_yaml(qos),
                                                                "topic_type_hash": th})
        counts[topic] = 0
        meta_topics.append({"topic_metadata": {"name": name, "type": msgtype, "serialization_format": "cdr",
                                               "offered_qos_profiles": qos, "type_description_hash": th},
                            "topic": topic})
    t_min = t_max = None
    seq = 0
    log_cls = msg_class("rcl_interfaces/msg/Log")
    for m in src.messages:
        if m.topic in drop:
            continue
        msgtype = src.topics[m.topic].msgtype
        data = m.data if m.topic in types else _restamp(msgtype, m.data, epoch_ns)
        log_t = epoch_ns + m.log_time_ns + 1_000_000  # received 1 ms after the stamp
        seq += 1
        w.add_message(channels[m.topic], log_time=log_t, data=data, publish_time=log_t - 500_000, sequence=seq)
        counts[m.topic] += 1
        if m.topic == "/camera/bearing" and counts[m.topic] % 50 == 1:
            log = log_cls(msg=f"frame {counts[m.topic]}", name="camera_driver", level=20)
            w.add_message(channels["/rosout"], log_time=log_t, data=serialize(log),
                          publish_time=log_t, sequence=seq)
            counts["/rosout"] += 1
        t_min = log_t if t_min is None else min(t_min, log_t)
        t_max = log_t if t_max is None else max(t_max, log_t)
    start, dur = t_min or 0, (t_max or 0) - (t_min or 0)
    info = {
        "version": 9,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": dur},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": sum(counts.values()),
        "topics_with_message_count": [{"topic_metadata": t["topic_metadata"], "message_count": counts[t["topic"]]}
                                      for t in meta_topics],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [path.name],
        "files": [{"path": path.name, "starting_time": {"nanoseconds_since_epoch": start},
                   "duration": {"nanoseconds": dur}, "message_count": sum(counts.values())}],
        "custom_data": None,
        "ros_distro": "jazzy",
    }
    w.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(info)})
    w.finish()  # type: ignore[no-untyped-call]
    stream.close()
    if with_metadata:
        (out / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}))
        return out
    return path


# --- damaged bags ------------------------------------------------------------------------------


def copy_bag(src: Path, dst: Path) -> Path:
    """Copy a bag directory."""
    shutil.copytree(src, dst)
    return dst


def truncate_bag(src: Path, dst: Path, fraction: float = 0.6) -> Path:
    """Copy ``src`` and cut its MCAP file at ``fraction`` of its size, as a crash would (no metadata.yaml)."""
    copy_bag(src, dst)
    f = mcap_file(dst)
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * fraction)])
    (dst / "metadata.yaml").unlink()
    return dst


def chunk_offsets(path: Path) -> list[tuple[int, int]]:
    """(offset, length) of every top-level chunk record of an MCAP file."""
    data = path.read_bytes()
    pos, out = 8, []
    while pos + 9 <= len(data):
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if op == 0x06:
            out.append((pos, length))
        if op == 0x02:  # footer
            break
        pos += 9 + length
    return out


def corrupt_chunk(src: Path, dst: Path, index: int = 1) -> Path:
    """Copy ``src`` and overwrite bytes in the middle of chunk ``index``'s payload (CRC mismatch)."""
    copy_bag(src, dst)
    f = mcap_file(dst)
    data = bytearray(f.read_bytes())
    offsets = chunk_offsets(f)
    pos, length = offsets[min(index, len(offsets) - 1)]
    mid = pos + 9 + length // 2
    data[mid: mid + 64] = bytes((b ^ 0x5A) for b in data[mid: mid + 64])
    f.write_bytes(bytes(data))
    return dst


def python() -> str:
    """The interpreter of this test run."""
    return sys.executable


def args(*items: Any) -> Sequence[str]:
    """str() every item."""
    return [str(i) for i in items]


def read(path: Path) -> Bag:
    """:func:`read_bag` (re-exported for the tests)."""
    return read_bag(path)


class InputPublisher:
    """Publishes a bag's replay inputs (and its latched encounter record) from a private rclpy context."""

    def __init__(self, node_name: str = "bag_test_publisher") -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions

        from spiral_avoid.nodes import topics

        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(node_name, context=self.context)
        self.pubs = {
            t.root_name: self.node.create_publisher(msg_class(t.type_name), t.name, topics.qos_for(t))
            for t in (topics.CAMERA_BEARING, topics.ATTITUDE, topics.VELOCITY, topics.ENCOUNTER)
        }

    def wait_for_subscribers(self, names: Iterable[str], timeout_s: float = 20.0) -> None:
        """Block until every named topic has a subscriber."""
        import time

        end = time.monotonic() + timeout_s
        names = list(names)
        while any(self.pubs[n].get_subscription_count() < 1 for n in names):
            if time.monotonic() > end:
                raise TimeoutError(f"no subscriber on {names}")
            time.sleep(0.05)
        time.sleep(0.5)  # discovery is not symmetric: let the subscriber side match us too

    def type_hash(self, topic: str) -> str:
        """RIHS01 hash of our publisher's type, as DDS discovery reports it."""
        info = self.node.get_publishers_info_by_topic(topic)[0]
        return "RIHS01_" + bytes(info.topic_type_hash.value).hex()

    def close(self) -> None:
        from rclpy.utilities import try_shutdown

        self.node.destroy_node()  # type: ignore[no-untyped-call]
        try_shutdown(context=self.context)


def filtered_copy(src: Bag, out: Path, keep: Any) -> Path:
    """Copy ``src`` (same definitions, bytes and log times) keeping the messages ``keep(msg)`` accepts."""
    from spiral_avoid.bags.writer import BagWriter

    with BagWriter(out, custom_data=src.custom_data) as w:
        for name, info in src.topics.items():
            w.add_topic(name, info.msgtype, definition=info.definition or None)
        for m in src.messages:
            if keep(m):
                w.write(m.topic, m.data, m.log_time_ns, publish_time_ns=m.publish_time_ns)
    return out


def file_compressed_bag(src: Path, dst: Path) -> Path:
    """Copy ``src`` as ``ros2 bag record --compression-mode file --compression-format zstd`` leaves
    it: each storage file replaced by ``<name>.zstd`` and metadata.yaml saying so (rosbag2's
    SequentialCompressionWriter)."""
    import zstandard

    copy_bag(src, dst)
    meta_path = dst / "metadata.yaml"
    doc = yaml.safe_load(meta_path.read_text())
    info = doc["rosbag2_bagfile_information"]
    renamed = []
    for rel in info["relative_file_paths"]:
        f = dst / rel
        (dst / f"{rel}.zstd").write_bytes(zstandard.ZstdCompressor().compress(f.read_bytes()))
        f.unlink()
        renamed.append(f"{rel}.zstd")
    info["relative_file_paths"] = renamed
    for entry in info.get("files") or []:
        entry["path"] = f"{entry['path']}.zstd"
    info["compression_format"], info["compression_mode"] = "zstd", "FILE"
    meta_path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return dst

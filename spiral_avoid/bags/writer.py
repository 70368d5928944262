"""rosbag2-compatible bag writer: one MCAP file plus ``metadata.yaml`` in a bag directory.

Layout (what ``ros2 bag record -s mcap`` on Jazzy writes): ``DIR/metadata.yaml`` (rosbag2
metadata version 9, ``storage_identifier: mcap``) and ``DIR/DIR_0.mcap`` with profile ``ros2``,
one schema per message type (``ros2msg`` encoding, complete definition with dependencies, see
:mod:`spiral_avoid.bags.schemas`), one channel per topic (``cdr`` encoding, channel metadata
``offered_qos_profiles`` (YAML) and ``topic_type_hash`` (RIHS01)), CDR messages, and at close a
``rosbag2`` metadata record, the summary section and the footer.

Crash safety: messages are collected in an MCAP chunk that is written out and handed to the
operating system (not fsync'ed) whenever it exceeds ``chunk_size`` bytes or ``flush_period_s`` of
wall time has passed since the last flush (checked on every write and by :meth:`BagWriter.tick`).
Every record outside chunks goes to the OS at once, since the output stream is unbuffered. A
process killed at any point (SIGKILL included) therefore leaves a valid MCAP prefix holding every
flushed chunk: only the messages of the open chunk (at most ``flush_period_s`` of data) are lost,
the summary and footer are missing, and the readers here report the file as truncated.
``metadata.yaml`` is rewritten (atomically) at every flush with the counts of flushed messages, so
a killed recording is still a bag ``ros2 bag play`` opens; :meth:`BagWriter.close` writes the final one.

The writer keeps no wall-clock time in the file: the same calls give the same bytes.
"""

from __future__ import annotations

import io
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import yaml
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from spiral_avoid.bags.schemas import message_definition, normalize_type, serialize, type_hash

METADATA_VERSION = 9
LIBRARY = "spiral_avoid.bags"
DEFAULT_CHUNK_SIZE = 256 * 1024
DEFAULT_FLUSH_PERIOD_S = 0.5

QosDict = dict[str, Any]
"""One offered QoS profile in rosbag2's metadata-v9 form (history/reliability/... as lower-case names)."""


class BagWriteError(Exception):
    """The bag cannot be created or written."""


class _RawSink(io.RawIOBase):
    """Unbuffered file sink with ``tell``: every write reaches the OS immediately."""

    def __init__(self, path: Path) -> None:
        super().__init__()
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self._pos = 0

    def writable(self) -> bool:
        return True

    def write(self, b: Any) -> int:
        view = memoryview(b)
        total = 0
        while total < len(view):
            total += os.write(self._fd, view[total:])
        self._pos += total
        return total

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        return None

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if not self.closed:
            os.close(self._fd)
        super().close()


class _Sink:
    """What the MCAP writer writes to: not a ``RawIOBase``, so it is not wrapped in a buffer."""

    def __init__(self, raw: _RawSink) -> None:
        self.raw = raw

    def write(self, b: Any) -> int:
        return self.raw.write(b)

    def tell(self) -> int:
        return self.raw.tell()

    def flush(self) -> None:
        return None


@dataclass
class TopicRecord:
    """One registered topic: channel id, type, QoS profiles, hash and message counts."""

    topic: str
    msgtype: str
    channel_id: int
    offered_qos: list[QosDict]
    type_hash: str
    count: int = 0
    flushed_count: int = 0


def qos_yaml(profiles: Sequence[QosDict]) -> str:
    """The ``offered_qos_profiles`` channel-metadata string (YAML list, as rosbag2 writes it)."""
    if not profiles:
        return ""
    return str(yaml.safe_dump(list(profiles), default_flow_style=False, sort_keys=False)).strip()


def default_qos(*, durability: str = "volatile", reliability: str = "reliable", depth: int = 0,
                deadline_ns: int | None = None) -> QosDict:
    """A QoS profile dict; ``None`` durations are infinite (rmw's ``{9223372036, 854775807}``)."""

    def dur(ns: int | None) -> dict[str, int]:
        if ns is None:
            return {"sec": 9223372036, "nsec": 854775807}
        return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}

    return {
        "history": "unknown",
        "depth": depth,
        "reliability": reliability,
        "durability": durability,
        "deadline": dur(deadline_ns),
        "lifespan": dur(None),
        "liveliness": "automatic",
        "liveliness_lease_duration": dur(None),
        "avoid_ros_namespace_conventions": False,
    }


class BagWriter:
    """Write a rosbag2 MCAP bag directory; use as a context manager or call :meth:`close`.

    ``path`` must not exist. ``custom_data`` (str -> str) goes to ``metadata.yaml``; ``metadata``
    (name -> str dict) is written at once as MCAP metadata records (so it survives a crash).
    Log times are nanoseconds in whatever time base the caller uses (sim time for this project).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_period_s: float = DEFAULT_FLUSH_PERIOD_S,
        compression: str = "none",
        custom_data: Mapping[str, str] | None = None,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        ros_distro: str = "jazzy",
    ) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise BagWriteError(f"{self.path} exists already; not overwriting it")
        comp = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}
        if compression not in comp:
            raise BagWriteError(f"unknown compression {compression!r} (none, zstd, lz4)")
        try:
            self.path.mkdir(parents=True)
            self.file_name = f"{self.path.name}_0.mcap"
            self._raw = _RawSink(self.path / self.file_name)
        except OSError as exc:
            raise BagWriteError(f"cannot create bag {self.path}: {exc.strerror or exc}") from exc
        self.compression = compression
        self.chunk_size = chunk_size
        self.flush_period_s = flush_period_s
        self.custom_data = dict(custom_data or {})
        self.ros_distro = ros_distro
        self.topics: dict[str, TopicRecord] = {}
        self._schemas: dict[str, int] = {}
        self._mcap = McapWriter(
            _Sink(self._raw),  # type: ignore[arg-type]
            chunk_size=chunk_size,
            compression=comp[compression],
            enable_crcs=True,
        )
        self._mcap.start(profile="ros2", library=LIBRARY)
        for name, data in (metadata or {}).items():
            self._mcap.add_metadata(name, dict(data))
        self._min_ns: int | None = None
        self._max_ns: int | None = None
        self._flushed_min_ns: int | None = None
        self._flushed_max_ns: int | None = None
        self._unflushed = 0
        self._last_flush = time.monotonic()
        self.closed = False
        self.flushes = 0
        self._write_metadata_yaml(final=False)

    # --- topics --------------------------------------------------------------------------------

    def add_topic(
        self,
        topic: str,
        msgtype: str,
        *,
        offered_qos: Sequence[QosDict] | None = None,
        definition: str | None = None,
        topic_type_hash: str | None = None,
    ) -> TopicRecord:
        """Register ``topic`` of ``msgtype`` (``pkg/msg/Name``); returns its record (idempotent per topic)."""
        name = normalize_type(msgtype)
        existing = self.topics.get(topic)
        if existing is not None:
            if existing.msgtype != name:
                raise BagWriteError(f"topic {topic} already has type {existing.msgtype}, not {name}")
            return existing
        schema_id = self._schemas.get(name)
        if schema_id is None:
            text = definition if definition is not None else message_definition(name)
            schema_id = self._mcap.register_schema(name=name, encoding="ros2msg", data=text.encode("utf-8"))
            self._schemas[name] = schema_id
        qos = [dict(q) for q in (offered_qos if offered_qos is not None else [default_qos()])]
        th = topic_type_hash if topic_type_hash is not None else type_hash(name)
        channel_id = self._mcap.register_channel(
            topic=topic,
            message_encoding="cdr",
            schema_id=schema_id,
            metadata={"offered_qos_profiles": qos_yaml(qos), "topic_type_hash": th},
        )
        rec = TopicRecord(topic, name, channel_id, qos, th)
        self.topics[topic] = rec
        return rec

    # --- messages ------------------------------------------------------------------------------

    def write(self, topic: str, data: bytes, log_time_ns: int, *, publish_time_ns: int | None = None,
              sequence: int = 0) -> None:
        """Write one CDR-serialized message on a registered topic at ``log_time_ns``."""
        if self.closed:
            raise BagWriteError("bag is closed")
        rec = self.topics.get(topic)
        if rec is None:
            raise BagWriteError(f"topic {topic} was not added")
        t = max(0, int(log_time_ns))
        self._mcap.add_message(
            channel_id=rec.channel_id,
            log_time=t,
            data=bytes(data),
            publish_time=t if publish_time_ns is None else max(0, int(publish_time_ns)),
            sequence=sequence & 0xFFFFFFFF,
        )
        rec.count += 1
        self._min_ns = t if self._min_ns is None else min(self._min_ns, t)
        self._max_ns = t if self._max_ns is None else max(self._max_ns, t)
        self._unflushed += len(data) + 31
        if self._unflushed >= self.chunk_size or time.monotonic() - self._last_flush >= self.flush_period_s:
            self.flush()

    def write_msg(self, topic: str, msg: Any, log_time_ns: int, **kwargs: Any) -> None:
        """Serialize a ROS message (:func:`~spiral_avoid.bags.schemas.serialize`) and write it."""
        self.write(topic, serialize(msg), log_time_ns, **kwargs)

    def tick(self) -> None:
        """Flush if ``flush_period_s`` passed since the last flush (call it from a wall-clock timer)."""
        if not self.closed and time.monotonic() - self._last_flush >= self.flush_period_s:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk, hand everything to the OS and refresh ``metadata.yaml``."""
        if self.closed:
            return
        self._last_flush = time.monotonic()
        if self._unflushed == 0 and self.flushes > 0:
            return
        self._mcap.flush()  # type: ignore[no-untyped-call]
        self._unflushed = 0
        self.flushes += 1
        for rec in self.topics.values():
            rec.flushed_count = rec.count
        self._flushed_min_ns, self._flushed_max_ns = self._min_ns, self._max_ns
        self._write_metadata_yaml(final=False)

    def close(self) -> None:
        """Write the last chunk, the ``rosbag2`` metadata record, summary, footer and ``metadata.yaml``."""
        if self.closed:
            return
        self._mcap.flush()  # type: ignore[no-untyped-call]
        for rec in self.topics.values():
            rec.flushed_count = rec.count
        self._flushed_min_ns, self._flushed_max_ns = self._min_ns, self._max_ns
        info = self._metadata()
        self._mcap.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(info, sort_keys=False)})
        self._mcap.finish()  # type: ignore[no-untyped-call]
        self._raw.close()
        self.closed = True
        self._write_metadata_yaml(final=True)

    def abort(self) -> None:
        """Stop without a summary (leaves what was flushed, like a crash)."""
        if not self.closed:
            self._raw.close()
            self.closed = True

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    # --- metadata.yaml -------------------------------------------------------------------------

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return sum(r.count for r in self.topics.values())

    def _metadata(self) -> dict[str, Any]:
        start = self._flushed_min_ns or 0
        duration = (self._flushed_max_ns or 0) - start if self._flushed_max_ns is not None else 0
        count = sum(r.flushed_count for r in self.topics.values())
        return {
            "version": METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": r.topic,
                        "type": r.msgtype,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": r.offered_qos,
                        "type_description_hash": r.type_hash,
                    },
                    "message_count": r.flushed_count,
                }
                for r in self.topics.values()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.file_name],
            "files": [
                {
                    "path": self.file_name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": count,
                }
            ],
            "custom_data": dict(self.custom_data),
            "ros_distro": self.ros_distro,
        }

    def _write_metadata_yaml(self, *, final: bool) -> None:
        doc = {"rosbag2_bagfile_information": self._metadata()}
        text = yaml.safe_dump(doc, default_flow_style=False, sort_keys=False)
        tmp = self.path / "metadata.yaml.tmp"
        try:
            tmp.write_text(text, encoding="utf-8")
            os.replace(tmp, self.path / "metadata.yaml")
        except OSError as exc:
            if final:
                raise BagWriteError(f"cannot write {self.path / 'metadata.yaml'}: {exc}") from exc

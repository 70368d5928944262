"""Read rosbag2 bags (MCAP storage, or sqlite3 through rosbags) robustly, damaged ones included.

Accepts a bag directory (with or without ``metadata.yaml``), a bare ``.mcap`` file, or the
``metadata.yaml`` itself. File-compressed bags (rosbag2 ``--compression-mode file``, zstd:
``*.mcap.zstd``, as rosbag2's ``SequentialCompressionReader`` reads them) are decompressed in memory;
message-compressed chunks are MCAP's own chunk compression and read as usual.

MCAP files are read front to back, record by record (the ``mcap``
library's record parsers, no seeking), so a file whose summary and footer are missing (a recorder
killed mid-run) yields every message of its complete chunks and is reported as ``truncated``. A
chunk whose CRC does not match, or that does not decompress, is skipped and reported; reading
goes on with the next record. Schemas and channels repeated in the summary section are used for
messages whose defining chunk was lost. Messages are returned in log-time order (file order
among equal times).

Unreadable input (missing path, permission denied, not an MCAP file, nothing inside) raises
:class:`BagReadError` with a one-line message.

A bag recorded under a vehicle namespace (``spiral-avoid-launch --namespace /uav1 --record``: topics
``/uav1/camera/bearing``, ``/uav1/clock``, ...) is read as the root-namespace one: when the bag holds
no contract topic at its root name but holds contract topics under exactly one namespace, that
namespace is :attr:`Bag.namespace` and is stripped from the names of the topics under it (so
replay, report and ``--map`` work on it unchanged); a bag with several vehicles' namespaces is read
as it is, with a problem naming them (``--map`` picks one). ``/diagnostics`` is shared by every
vehicle: its statuses are named by the node's fully qualified name (``uav1/quadrotor_sim``, see
:mod:`spiral_avoid.nodes.naming`), which readers resolve with :attr:`Bag.namespace`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from spiral_avoid.bags.schemas import SchemaError, msg_class, normalize_type, typestore

MCAP_MAGIC = b"\x89MCAP0\r\n"
ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
"""A zstd frame: rosbag2's ``--compression-mode file --compression-format zstd`` writes each storage
file as one (``<name>.mcap.zstd``, ``compression_mode: FILE`` in metadata.yaml)."""


class BagReadError(Exception):
    """The bag cannot be read at all; the message is one line naming the path and the reason."""


@dataclass(frozen=True)
class TopicInfo:
    """A topic of the bag: type, schema (definition text and its encoding), QoS YAML, hash, count."""

    topic: str
    msgtype: str
    definition: str
    schema_encoding: str
    message_encoding: str
    offered_qos: str
    type_hash: str
    count: int


@dataclass(frozen=True)
class BagMessage:
    """One serialized message: topic, log and publish time (ns), CDR bytes."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass
class Bag:
    """Everything read from a bag, plus what went wrong while reading it."""

    path: Path
    files: list[Path]
    topics: dict[str, TopicInfo]
    messages: list[BagMessage]
    metadata: dict[str, Any] | None = None
    custom_data: dict[str, str] = field(default_factory=dict)
    mcap_metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    corrupted: bool = False
    problems: list[str] = field(default_factory=list)
    profile: str = ""
    library: str = ""
    namespace: str = ""
    """The vehicle namespace the bag was recorded under (``/uav1``), stripped from its topic names; '' = root."""

    @property
    def damaged(self) -> bool:
        """True when part of the bag could not be read (truncated or corrupted)."""
        return self.truncated or self.corrupted

    def counts(self) -> dict[str, int]:
        """Messages read per topic."""
        return dict(Counter(m.topic for m in self.messages))

    def on(self, topic: str) -> list[BagMessage]:
        """Messages of ``topic`` in log-time order."""
        return [m for m in self.messages if m.topic == topic]

    def decode(self, msg: BagMessage) -> Any:
        """Deserialize ``msg`` (CDR) into its rclpy message class; raises :class:`SchemaError`."""
        return decode(self.topics[msg.topic].msgtype, msg.data)

    def summary_line(self) -> str:
        """One line: message and topic counts and the damage, if any."""
        state = "truncated" if self.truncated else "corrupted" if self.corrupted else "complete"
        return f"{self.path}: {len(self.messages)} messages on {len(self.topics)} topics ({state})"


def decode(msgtype: str, data: bytes) -> Any:
    """CDR bytes -> rclpy message of ``msgtype``, or for the bag-only ``spiral_avoid/msg/*`` records
    (``msg_defs/``, no rclpy class) a rosbags message; raises :class:`SchemaError` when it does not decode."""
    from rclpy.serialization import deserialize_message

    if msgtype.startswith("spiral_avoid/"):
        try:
            return typestore().deserialize_cdr(data, normalize_type(msgtype))
        except Exception as exc:  # rosbags raises several error types
            raise SchemaError(f"a {msgtype} message does not deserialize ({type(exc).__name__})") from exc
    cls = msg_class(msgtype)
    try:
        return deserialize_message(data, cls)
    except Exception as exc:  # rclpy raises its own internal error types
        raise SchemaError(f"a {msgtype} message does not deserialize ({type(exc).__name__})") from exc


# --- path resolution ---------------------------------------------------------------------------


def _load_metadata(path: Path, problems: list[str]) -> dict[str, Any] | None:
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        problems.append(f"{path.name} is unreadable ({first}); reading the storage files without it")
        return None
    info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        problems.append(f"{path.name} has no rosbag2_bagfile_information; reading the storage files without it")
        return None
    return info


def _resolve(path: Path, problems: list[str]) -> tuple[Path, list[Path], dict[str, Any] | None, str]:
    """(bag path, storage files, metadata or None, storage id)."""
    if not path.exists():
        raise BagReadError(f"{path}: no such file or directory")
    if path.is_file() and path.name == "metadata.yaml":
        path = path.parent
    if path.is_dir():
        meta_path = path / "metadata.yaml"
        meta = _load_metadata(meta_path, problems) if meta_path.exists() else None
        storage = str(meta.get("storage_identifier", "")) if meta else ""
        files: list[Path] = []
        if meta:
            for rel in meta.get("relative_file_paths") or []:
                f = path / str(rel)
                if f.is_file():
                    files.append(f)
                else:
                    problems.append(f"metadata.yaml lists {rel}, which is missing")
        if not files:
            files = sorted(path.glob("*.mcap")) or sorted(path.glob("*.mcap.zstd"))
            if files:
                storage = storage or "mcap"
        if not files:
            db3 = sorted(path.glob("*.db3"))
            if db3:
                return path, db3, meta, "sqlite3"
            try:
                next(path.iterdir(), None)
            except PermissionError as exc:
                raise BagReadError(f"{path}: permission denied") from exc
            raise BagReadError(f"{path}: no .mcap file in this directory (not a rosbag2 MCAP bag)")
        if storage and storage not in ("mcap", "sqlite3"):
            problems.append(f"metadata.yaml names storage {storage!r}; reading the files as MCAP")
        return path, files, meta, "sqlite3" if storage == "sqlite3" else "mcap"
    if path.suffix == ".db3":
        return path.parent, [path], None, "sqlite3"
    return path, [path], None, "mcap"


# --- MCAP scanning -----------------------------------------------------------------------------


@dataclass
class _Scan:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    raw: list[tuple[int, int, int, bytes]] = field(default_factory=list)  # channel, log, publish, data
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    header: Header | None = None
    footer: bool = False
    truncated: bool = False
    corrupted: bool = False
    problems: list[str] = field(default_factory=list)


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def _take(scan: _Scan, rec: Any) -> None:
    if isinstance(rec, Schema):
        scan.schemas.setdefault(rec.id, rec)
    elif isinstance(rec, Channel):
        scan.channels.setdefault(rec.id, rec)
    elif isinstance(rec, Message):
        scan.raw.append((rec.channel_id, rec.log_time, rec.publish_time, bytes(rec.data)))
    elif isinstance(rec, Metadata):
        scan.metadata[rec.name] = dict(rec.metadata)


def _decompress_file(path: Path, data: bytes, scan: _Scan) -> bytes:
    """The MCAP bytes of a file-compressed storage file (rosbag2 file compression, zstd). A file cut
    short yields what decompresses, which the MCAP scan then reports as truncated."""
    import zstandard

    out = io.BytesIO()
    try:
        with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data), read_across_frames=True) as reader:
            while chunk := reader.read(1 << 20):
                out.write(chunk)
    except zstandard.ZstdError as exc:
        if not out.tell():
            raise BagReadError(f"{path}: zstd-compressed, but does not decompress ({exc})") from exc
        scan.problems.append(f"{path.name}: the zstd stream stops after {out.tell()} bytes ({exc})")
    body = out.getvalue()
    if not body:
        raise BagReadError(f"{path}: zstd-compressed, but holds nothing")
    return body


def _scan_mcap(path: Path, scan: _Scan) -> None:  # noqa: C901, PLR0915 (over the size limits: to be split)
    try:
        data = path.read_bytes()
    except PermissionError as exc:
        raise BagReadError(f"{path}: permission denied") from exc
    except IsADirectoryError as exc:
        raise BagReadError(f"{path}: is a directory") from exc
    except OSError as exc:
        raise BagReadError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    name = path.name
    if not data:
        raise BagReadError(f"{path}: empty file (0 bytes)")
    if data.startswith(ZSTD_MAGIC):
        data = _decompress_file(path, data, scan)
    if not data.startswith(MCAP_MAGIC):
        if len(data) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(data):
            raise BagReadError(f"{path}: truncated before the end of the MCAP magic ({len(data)} bytes)")
        raise BagReadError(f"{path}: not an MCAP file (bad magic)")
    pos, n = len(MCAP_MAGIC), len(data)
    while pos < n:
        if pos + 9 > n:
            scan.truncated = True
            scan.problems.append(f"{name} ends inside a record header at byte {pos} (truncated)")
            return
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        start, end = pos + 9, pos + 9 + length
        if end > n:
            scan.truncated = True
            what = Opcode(opcode).name.lower() if opcode in Opcode._value2member_map_ else f"opcode {opcode}"
            scan.problems.append(f"{name} ends inside a {what} record at byte {pos} of {n} (truncated)")
            return
        body = data[start:end]
        try:
            if opcode == Opcode.CHUNK:
                chunk = Chunk.read(_stream(body))
                try:
                    records = breakup_chunk(chunk, validate_crc=True)
                except Exception as exc:  # CRC mismatch, bad compression, garbled records
                    scan.corrupted = True
                    first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                    scan.problems.append(
                        f"{name}: chunk at byte {pos} is corrupted ({first}); its messages are skipped")
                else:
                    for rec in records:
                        _take(scan, rec)
            elif opcode == Opcode.MESSAGE:
                _take(scan, Message.read(_stream(body), length))
            elif opcode == Opcode.SCHEMA:
                _take(scan, Schema.read(_stream(body)))
            elif opcode == Opcode.CHANNEL:
                _take(scan, Channel.read(_stream(body)))
            elif opcode == Opcode.METADATA:
                _take(scan, Metadata.read(_stream(body)))
            elif opcode == Opcode.HEADER:
                scan.header = Header.read(_stream(body))
            elif opcode == Opcode.FOOTER:
                Footer.read(_stream(body))
                scan.footer = True
                return
        except Exception as exc:  # a garbled record outside a chunk: nothing after it can be trusted
            scan.corrupted = True
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            scan.problems.append(f"{name}: record at byte {pos} is malformed ({first}); stopped reading there")
            return
        pos = end
    scan.truncated = True
    scan.problems.append(f"{name} has no footer (truncated after byte {n}: the recording did not close the file)")


def _read_mcap_files(files: list[Path]) -> tuple[_Scan, list[tuple[str, int, int, bytes]], dict[str, TopicInfo]]:
    messages: list[tuple[str, int, int, bytes]] = []
    topics: dict[str, TopicInfo] = {}
    merged = _Scan()
    for f in files:
        scan = _Scan()
        _scan_mcap(f, scan)
        merged.truncated |= scan.truncated
        merged.corrupted |= scan.corrupted
        merged.problems.extend(scan.problems)
        merged.metadata.update(scan.metadata)
        merged.header = merged.header or scan.header
        orphans = 0
        for cid, log_t, pub_t, payload in scan.raw:
            ch = scan.channels.get(cid)
            if ch is None:
                orphans += 1
                continue
            messages.append((ch.topic, log_t, pub_t, payload))
        if orphans:
            merged.corrupted = True
            merged.problems.append(f"{f.name}: {orphans} messages of channels whose definition was lost are skipped")
        for ch in scan.channels.values():
            schema = scan.schemas.get(ch.schema_id)
            msgtype = schema.name if schema is not None else ""
            if msgtype:
                with contextlib.suppress(SchemaError):
                    msgtype = normalize_type(msgtype)
            if ch.topic in topics and topics[ch.topic].msgtype != msgtype:
                merged.problems.append(f"topic {ch.topic} has two types ({topics[ch.topic].msgtype}, {msgtype})")
                continue
            topics.setdefault(ch.topic, TopicInfo(
                topic=ch.topic,
                msgtype=msgtype,
                definition=schema.data.decode("utf-8", "replace") if schema is not None else "",
                schema_encoding=schema.encoding if schema is not None else "",
                message_encoding=ch.message_encoding,
                offered_qos=ch.metadata.get("offered_qos_profiles", ""),
                type_hash=ch.metadata.get("topic_type_hash", ""),
                count=0,
            ))
    return merged, messages, topics


def _read_sqlite(path: Path, problems: list[str]) -> tuple[list[tuple[str, int, int, bytes]], dict[str, TopicInfo]]:
    from rosbags.rosbag2 import Reader

    try:
        with Reader(path) as reader:
            topics = {
                c.topic: TopicInfo(c.topic, normalize_type(c.msgtype), c.msgdef.data, "ros2msg", "cdr", "", c.digest, 0)
                for c in reader.connections
            }
            msgs = [(c.topic, int(t), int(t), bytes(raw)) for c, t, raw in reader.messages()]
    except Exception as exc:  # rosbags raises ReaderError and sqlite errors
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise BagReadError(f"{path}: cannot read the sqlite3 bag ({first})") from exc
    return msgs, topics


def read_bag(path: str | Path) -> Bag:
    """Read every readable message of the bag at ``path``; see the module docstring."""
    p = Path(path)
    problems: list[str] = []
    try:
        bag_path, files, meta, storage = _resolve(p, problems)
    except PermissionError as exc:
        raise BagReadError(f"{p}: permission denied") from exc
    truncated = corrupted = False
    header_profile = library = ""
    mcap_meta: dict[str, dict[str, str]] = {}
    if storage == "sqlite3":
        raw, topics = _read_sqlite(bag_path, problems)
    else:
        scan, raw, topics = _read_mcap_files(files)
        truncated, corrupted = scan.truncated, scan.corrupted
        problems.extend(scan.problems)
        mcap_meta = scan.metadata
        if scan.header is not None:
            header_profile, library = scan.header.profile, scan.header.library
    if not topics and not raw:
        reason = "; ".join(problems) if problems else "no channels and no messages"
        raise BagReadError(f"{p}: empty bag ({reason})")
    order = sorted(range(len(raw)), key=lambda i: (raw[i][1], i))
    messages = [BagMessage(raw[i][0], raw[i][1], raw[i][2], raw[i][3]) for i in order]
    counts = Counter(m.topic for m in messages)
    topics = {
        k: TopicInfo(v.topic, v.msgtype, v.definition, v.schema_encoding, v.message_encoding, v.offered_qos,
                     v.type_hash, counts.get(k, 0))
        for k, v in topics.items()
    }
    namespace, renamed = detect_namespace(list(topics), problems)
    if renamed:
        messages = [BagMessage(renamed.get(m.topic, m.topic), m.log_time_ns, m.publish_time_ns, m.data)
                    for m in messages]
        topics = {renamed.get(k, k): dataclasses.replace(v, topic=renamed.get(k, k)) for k, v in topics.items()}
    custom: dict[str, str] = {}
    if meta and isinstance(meta.get("custom_data"), dict):
        custom = {str(k): str(v) for k, v in meta["custom_data"].items()}
    return Bag(
        path=bag_path,
        files=files,
        topics=topics,
        messages=messages,
        metadata=meta,
        custom_data=custom,
        mcap_metadata=mcap_meta,
        truncated=truncated,
        corrupted=corrupted,
        problems=problems,
        profile=header_profile,
        library=library,
        namespace=namespace,
    )


def detect_namespace(names: list[str], problems: list[str]) -> tuple[str, dict[str, str]]:
    """(namespace, {recorded name: name read}) of a bag whose topics are ``names`` (see the module doc):
    ``("", {})`` for a root-namespace bag or an ambiguous one (then a line in ``problems``)."""
    from spiral_avoid.nodes.topics import ALL_TOPICS

    relative = [t.name for t in ALL_TOPICS if not t.name.startswith("/")]
    have = set(names)
    if any("/" + r in have for r in relative):
        return "", {}
    found = sorted({n[: -len(r) - 1] for n in names for r in relative
                    if n.endswith("/" + r) and len(n) > len(r) + 2 and n.startswith("/")})
    if not found:
        return "", {}
    if len(found) > 1:
        problems.append(f"the bag holds the topics of several namespaces ({', '.join(found)}); read as recorded "
                        "(select one vehicle with --map)")
        return "", {}
    ns = found[0]
    renamed = {n: n[len(ns):] for n in names if n.startswith(ns + "/") and n[len(ns):] not in have}
    return ns, renamed

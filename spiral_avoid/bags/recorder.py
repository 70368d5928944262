"""``recorder``: record topics of the running graph into a rosbag2 MCAP bag.

Usage::

    ros2 run spiral_avoid recorder --out DIR (--all | TOPIC ...) [--exclude REGEX] [--use-sim-time]
        [--duration S] [--flush-period S] [--chunk-size BYTES] [--wait-for-publishers T1,T2,...]
        [--ros-args ...]
    python -m spiral_avoid.bags.recorder ...

Subscribes raw (serialized CDR, never deserialized) to the given topics, or with ``--all`` to
every topic it discovers (discovery every ``--discovery-period`` s of wall time). Topics of the
project's contract (:mod:`spiral_avoid.nodes.topics`) are subscribed at start-up with the
contract's QoS, so nothing published after the recorder is up is missed; other topics when a
publisher is discovered, with a QoS that matches every publisher (reliable only if all publishers
are, transient-local, i.e. latched, if all are). Each topic's channel is created at its first
message with the publishers' offered QoS profiles and type hash as discovered, and its complete
message definition (:mod:`spiral_avoid.bags.schemas`).

Time base: the MCAP ``log_time`` of a message is the recorder node's clock when the message
arrived: sim time with ``--use-sim-time`` (or ``-p use_sim_time:=true``), which is what the graph
uses, so log times match the header stamps (0 until the first ``/clock`` message arrives);
wall time otherwise. ``publish_time`` is the publisher's DDS source timestamp (wall time, ns), as
``ros2 bag record`` writes it.

Crash safety (see :mod:`spiral_avoid.bags.writer`): chunks are flushed every ``--flush-period`` s
of wall time (default 0.5 s); a recorder killed with SIGKILL leaves a readable bag missing at most
the last flush period. SIGINT/SIGTERM close the bag properly (summary, footer, ``metadata.yaml``).
Prints ``recording to DIR`` on stdout once subscribed.

Namespace (``--ros-args -r __ns:=/uav1 -r /clock:=/uav1/clock``): every name, given or of the
contract, is resolved as the node resolves it, so the bag holds ``/uav1/camera/bearing``, ... (the
names the graph under ``/uav1`` uses; replay and report read such a bag as the root-namespace one, see
:mod:`spiral_avoid.bags.reader`); ``--all`` then records only that namespace's topics and the shared
one-token ones (``/diagnostics``, ``/rosout``, ...), never another vehicle's ``/uav2/...``.

Status: ``/diagnostics`` (status named ``recorder``, ``uav1/recorder`` under ``/uav1``: bag, messages,
topics, flushes, and ``count:<topic>``, the messages written of each topic, as named in the bag)
every ``--report-period`` s (default 1) of wall time.
With ``--wait-for-publishers`` the first report is held back until every listed topic has a
publisher matched to the recorder's subscription (checked every 0.1 s of wall time), so a
launcher that waits for the recorder's report (``spiral-avoid-launch --record``) starts the run
only once nothing the graph publishes can be missed.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from collections.abc import Sequence
from typing import Any

from spiral_avoid.bags.contract import BY_NAME, qos_from_profile
from spiral_avoid.bags.records import encounter_from_json_cdr, write_encounter_record
from spiral_avoid.bags.schemas import SchemaError, msg_class, normalize_type
from spiral_avoid.bags.writer import DEFAULT_CHUNK_SIZE, DEFAULT_FLUSH_PERIOD_S, BagWriteError, BagWriter, QosDict

NODE_NAME = "recorder"
ENCOUNTER_TYPE = "std_msgs/msg/String"
SUB_DEPTH = 100


def _hash_string(th: Any) -> str:
    version = int(getattr(th, "version", -1))
    value = bytes(getattr(th, "value", b""))
    if version == 1 and any(value):
        return "RIHS01_" + value.hex()
    return ""


COUNT_KEY = "count:"
"""Prefix of the per-topic message counts in the recorder's ``/diagnostics`` status."""


def make_recorder_node(writer: BagWriter, *, topics: Sequence[str] | None, exclude: str | None = None,  # noqa: C901 (over the size limits: to be split)
                       discovery_period_s: float = 0.5, wait_for_publishers: Sequence[str] = (),
                       report_period_s: float = 1.0, **node_kwargs: Any) -> Any:
    """Build the recorder node (rclpy imported here so the module imports without a ROS environment)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.clock import Clock
    from rclpy.clock_type import ClockType
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from spiral_avoid.nodes.naming import node_status_name
    from spiral_avoid.nodes.topics import DIAGNOSTICS, ENCOUNTER, qos_for

    class RecorderNode(Node):
        """Raw subscriptions to the recorded topics; writes every message to ``writer``."""

        def __init__(self) -> None:
            super().__init__(NODE_NAME, **node_kwargs)
            self.writer = writer
            # Every name is resolved as this node resolves it (namespace, remap rules): what the bag holds.
            self.namespace = str(self.get_namespace()).rstrip("/")
            self.contract = {self.resolve_topic_name(t.name): t for t in BY_NAME.values()}
            self.encounter_topic = self.resolve_topic_name(ENCOUNTER.name)
            self.wanted = None if topics is None else list(dict.fromkeys(self.resolve_topic_name(t) for t in topics))
            self.exclude = re.compile(exclude) if exclude else None
            self.subs: dict[str, Any] = {}
            self.types: dict[str, str] = {}
            self.skipped: set[str] = set()
            self.received = 0
            self.waiting_for = [self.resolve_topic_name(t) for t in dict.fromkeys(wait_for_publishers) if t]
            """Topics that must have a matched publisher before the first /diagnostics report."""
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            for name in self.wanted if self.wanted is not None else list(self.contract):
                t = self.contract.get(name)
                if t is not None and self._selected(name):
                    self._subscribe(name, t.type_name, qos_for(t))
            self.discover()
            self.create_timer(discovery_period_s, self.discover, clock=steady)
            self.create_timer(max(0.05, writer.flush_period_s / 2.0) if writer.flush_period_s < 1e9 else 1.0,
                              self.writer.tick, clock=steady)
            self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS.name, qos_for(DIAGNOSTICS))
            self.create_timer(report_period_s, self.report, clock=steady)
            if self.waiting_for:
                self._log().info(f"reporting on /diagnostics once these topics have a publisher: "
                                 f"{', '.join(self.waiting_for)}")
                self.ready_timer = self.create_timer(0.1, self.check_ready, clock=steady)
            self.report()

        def unmatched(self) -> list[str]:
            """Topics of ``--wait-for-publishers`` without a publisher matched to our subscription yet."""
            return [t for t in self.waiting_for if t not in self.subs or self.subs[t].get_publisher_count() < 1]

        def check_ready(self) -> None:
            """Report as soon as every awaited topic has a matched publisher."""
            if not self.unmatched():
                self._log().info(f"every awaited topic has a publisher ({len(self.waiting_for)}): reporting")
                self.waiting_for = []
                self.destroy_timer(self.ready_timer)
                self.report()

        def report(self) -> None:
            """Publish the recorder's status on ``/diagnostics`` (so launchers can wait for it)."""
            if self.waiting_for:
                return
            st = DiagnosticStatus(level=DiagnosticStatus.OK, name=node_status_name(self), hardware_id="spiral_avoid",
                                  message=f"recording to {self.writer.path}")
            values = {"messages": str(self.writer.message_count), "topics": str(len(self.writer.topics)),
                      "flushes": str(self.writer.flushes), "bag": str(self.writer.path),
                      **{f"{COUNT_KEY}{name}": str(rec.count) for name, rec in sorted(self.writer.topics.items())}}
            st.values = [KeyValue(key=k, value=v) for k, v in values.items()]
            arr = DiagnosticArray(status=[st])
            arr.header.stamp = self.get_clock().now().to_msg()
            self.diag_pub.publish(arr)

        def _selected(self, name: str) -> bool:
            if self.wanted is not None and name not in self.wanted:
                return False
            if self.wanted is None and not self._ours(name):
                return False
            return not (self.exclude is not None and self.exclude.search(name))

        def _ours(self, name: str) -> bool:
            """``--all`` under a namespace: the namespace's topics and the shared one-token ones
            (``/diagnostics``, ``/rosout``, ``/tf``), not another vehicle's (``/uav2/...``)."""
            if not self.namespace:
                return True
            return name.startswith(self.namespace + "/") or name.count("/") == 1

        def _log(self) -> Any:
            return self.get_logger()  # type: ignore[no-untyped-call]

        def discover(self) -> None:
            """Subscribe to newly discovered topics that have a publisher."""
            for name, types in self.get_topic_names_and_types():
                if name in self.subs or name in self.skipped or not self._selected(name):
                    continue
                infos = self.get_publishers_info_by_topic(name)
                if not infos:
                    continue
                if len(types) != 1:
                    self.skipped.add(name)
                    self._log().warning(f"not recording {name}: several types {types}")
                    continue
                self._subscribe(name, types[0], self._matching_qos(infos))

        def _matching_qos(self, infos: list[Any]) -> QoSProfile:
            reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
            latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
            return QoSProfile(  # type: ignore[no-untyped-call]
                history=HistoryPolicy.KEEP_LAST,
                depth=SUB_DEPTH,
                reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
            )

        def _subscribe(self, name: str, msgtype: str, qos: QoSProfile) -> None:
            try:
                cls = msg_class(msgtype)
                norm = normalize_type(msgtype)
            except SchemaError as exc:
                self.skipped.add(name)
                self._log().warning(f"not recording {name}: {exc}")
                return
            sub_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST,  # type: ignore[no-untyped-call]
                                 depth=max(SUB_DEPTH, qos.depth),
                                 reliability=qos.reliability, durability=qos.durability)
            self.types[name] = norm
            self.subs[name] = self.create_subscription(cls, name, self._callback(name), sub_qos, raw=True)
            self._log().info(f"recording {name} ({norm})")

        def _callback(self, topic: str) -> Any:
            def cb(data: bytes, info: Any) -> None:
                self.on_message(topic, data, info)

            return cb

        def _open_channel(self, name: str) -> None:
            infos = self.get_publishers_info_by_topic(name)
            offered: list[QosDict] = [qos_from_profile(i.qos_profile) for i in infos]
            hashes = [h for h in (_hash_string(i.topic_type_hash) for i in infos) if h]
            self.writer.add_topic(name, self.types[name], offered_qos=offered,
                                  topic_type_hash=hashes[0] if hashes else None)

        def on_message(self, topic: str, data: bytes, info: Any) -> None:
            """Write one serialized message (log time: node clock)."""
            if topic not in self.writer.topics:
                self._open_channel(topic)
            now = self.get_clock().now().nanoseconds
            pub = info.get("source_timestamp") if isinstance(info, dict) else None
            self.writer.write(topic, data, now, publish_time_ns=int(pub) if pub else now)
            self.received += 1
            if topic == self.encounter_topic and self.types.get(topic) == ENCOUNTER_TYPE:
                self._record_encounter(data, now)

        def _record_encounter(self, data: bytes, now: int) -> None:
            """The bag-only typed twin of the encounter JSON (:mod:`spiral_avoid.bags.records`)."""
            enc = encounter_from_json_cdr(data)
            if enc is None:
                self._log().warning(f"{self.encounter_topic}: not an encounter record; recorded as received only")
                return
            offered = self.writer.topics[self.encounter_topic].offered_qos
            # Next to the JSON topic it twins (namespaced with it, so a namespaced bag holds one namespace).
            write_encounter_record(self.writer, enc, now, offered_qos=offered, topic=f"{self.encounter_topic}_record")

    return RecorderNode()


def _split_argv(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    argv = list(argv)
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        return argv[:i], argv[i:]
    return argv, []


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="recorder", description=__doc__.splitlines()[0])
    ap.add_argument("topics", nargs="*", help="topics to record")
    ap.add_argument("--all", action="store_true", help="record every discovered topic")
    ap.add_argument("--out", "-o", required=True, help="bag directory to create (must not exist)")
    ap.add_argument("--exclude", help="regular expression of topics not to record")
    ap.add_argument("--use-sim-time", action="store_true", help="log times in sim time (/clock)")
    ap.add_argument("--duration", type=float, default=0.0, help="stop after this many wall seconds (0: until killed)")
    ap.add_argument("--flush-period", type=float, default=DEFAULT_FLUSH_PERIOD_S,
                    help="wall seconds between chunk flushes (crash-loss bound)")
    ap.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK_SIZE, help="bytes per MCAP chunk (max)")
    ap.add_argument("--discovery-period", type=float, default=0.5, help="wall seconds between topic discoveries")
    ap.add_argument("--compression", choices=("none", "zstd", "lz4"), default="none")
    ap.add_argument("--wait-for-publishers", default="", metavar="T1,T2,...",
                    help="report on /diagnostics only once each of these topics has a matched publisher")
    ap.add_argument("--report-period", type=float, default=1.0, help="wall seconds between /diagnostics reports")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """``ros2 run spiral_avoid recorder``; returns 0 on a clean stop, 2 on bad arguments or I/O errors."""
    raw = list(sys.argv[1:] if argv is None else argv)
    own, ros_args = _split_argv(raw)
    args = _parser().parse_args(own)
    if not args.all and not args.topics:
        print("error: give topics to record or --all", file=sys.stderr)
        return 2
    if not 0.01 <= args.report_period <= 3600.0:
        print(f"error: --report-period must be in [0.01, 3600] s, got {args.report_period:g}", file=sys.stderr)
        return 2
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.utilities import ok, try_shutdown

    from spiral_avoid.nodes.common import SHUTDOWN_AFTER_SIGNAL_S, STOP, shutdown_follows

    try:
        writer = BagWriter(args.out, chunk_size=args.chunk_size, flush_period_s=args.flush_period,
                           compression=args.compression, custom_data={"spiral_avoid.source": "recorder"})
    except BagWriteError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    STOP.install()  # before rclpy.init: a signal then stops the loop at a clean point (see StopSignals)
    rclpy.init(args=["recorder", *ros_args])
    node: Any = None
    status = 0
    try:
        overrides = [Parameter("use_sim_time", value=True)] if args.use_sim_time else []  # type: ignore[no-untyped-call]
        node = make_recorder_node(writer, topics=None if args.all else args.topics, exclude=args.exclude,
                                  discovery_period_s=args.discovery_period,
                                  wait_for_publishers=[t.strip() for t in args.wait_for_publishers.split(",")],
                                  report_period_s=args.report_period,
                                  parameter_overrides=overrides)
        print(f"recording to {args.out}", flush=True)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        deadline = time.monotonic() + args.duration if args.duration > 0 else None
        while ok() and not STOP.requested:  # a signal before rclpy's handler was there stops it too
            try:
                executor.spin_once(timeout_sec=0.1)
            except (KeyboardInterrupt, ExternalShutdownException, BagWriteError):
                raise
            except Exception:
                if not shutdown_follows(SHUTDOWN_AFTER_SIGNAL_S):
                    raise
                break  # the shutdown race of a signal during take_message (see nodes.common.run_node)
            if deadline is not None and time.monotonic() >= deadline:
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except BagWriteError as exc:
        print(f"error: {exc}", file=sys.stderr)
        status = 2
    finally:
        STOP.cleaning_up()  # no second signal cuts the bag's closing short
        try:
            writer.close()
        except (BagWriteError, OSError) as exc:
            print(f"error: closing {args.out}: {exc}", file=sys.stderr)
            status = 2
        if node is not None:
            node.destroy_node()
        try_shutdown()
    print(f"recorded {writer.message_count} messages on {len(writer.topics)} topics to {args.out}", flush=True)
    return status


if __name__ == "__main__":
    sys.exit(main())

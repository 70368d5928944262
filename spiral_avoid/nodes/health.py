"""The health record of a node: counters, input freshness, throttled logging and ``/diagnostics``."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.node import Node

from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.history import StampedHistory
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.loop_timing import LoopTiming
from spiral_avoid.nodes.naming import node_status_name
from spiral_avoid.nodes.qos_events import IncompatiblePublishers, Input
from spiral_avoid.nodes.stamps import now_s

_T = TypeVar("_T")


class _Stamped(Protocol):
    @property
    def t(self) -> float: ...


_S = TypeVar("_S", bound=_Stamped)



def logger(node: Node) -> Any:
    """``node.get_logger()`` (untyped in rclpy's stubs)."""
    return node.get_logger()  # type: ignore[no-untyped-call]


@dataclass(frozen=True)
class InputSpec:
    """An input watched for freshness: max age (s, sim time) and whether its absence is a warning."""

    max_age_s: float
    required: bool = True


class NodeHealth:
    """Counters, input freshness and throttled logging of one node; publishes ``/diagnostics``.

    Counters named ``rejected_*`` (bad input) and ``dropped_*`` (work skipped) raise the status to
    WARN when they grew since the previous report; a required input that is stale or was never
    received does too. The report runs on the wall (steady) clock, so it keeps reporting while the
    sim is paused, which is exactly when staleness matters; its stamp and ages are node-clock time.
    """

    def __init__(
        self,
        node: Node,
        inputs: Mapping[str, InputSpec],
        *,
        period_s: float = 1.0,
        log_period_s: float = 2.0,
        callback_group: Any = None,
    ) -> None:
        self.node = node
        self.inputs = dict(inputs)
        self.log_period_s = log_period_s
        self.counters: dict[str, int] = {}
        self._info: dict[str, str] = {}
        self._last_stamp: dict[str, float] = {}
        self._last_log: dict[str, float] = {}
        self._reported: dict[str, int] = {}
        self._lock = threading.RLock()  # callbacks of several groups may update it concurrently
        self.loop: LoopTiming | None = None
        """The node's control-rate loop timing, reported as ``loop_*`` values (see :meth:`time_loop`)."""
        # not rate-limited: IncompatiblePublishers warns once per publisher already
        self._unheard = IncompatiblePublishers(node, (), lambda text: logger(node).warning(text))
        self._pub = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS.name, topics.qos_for(topics.DIAGNOSTICS))
        self._timer = node.create_timer(
            period_s, self.publish, callback_group=callback_group, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )

    def time_loop(self, period_s: float) -> LoopTiming:
        """Start reporting the jitter of the node's control-rate loop; the node calls ``.tick`` on the result."""
        self.loop = LoopTiming(period_s)
        return self.loop

    def watch_publishers(self, name: str, subscription: Any, type_name: str) -> None:
        """Report publishers that cannot reach input ``name`` (``subscription``, of ``pkg/msg/Type``
        ``type_name``): incompatible QoS or type, checked at every report (:mod:`.qos_events`)."""
        self._unheard.inputs = (*self._unheard.inputs, Input(name, subscription, type_name))

    def count(self, key: str, n: int = 1) -> int:
        """Add ``n`` to counter ``key``; returns the new value."""
        with self._lock:
            self.counters[key] = self.counters.get(key, 0) + n
            return self.counters[key]

    def info(self, **values: str) -> None:
        """Set free-form key-values reported after the counters."""
        with self._lock:
            self._info.update(values)

    def accept(self, name: str, parse: Callable[[Any], _T], msg: Any, stamp_of: Callable[[_T], float]) -> _T | None:
        """Parse ``msg`` of input ``name``: count and log a rejection (None) or mark the input seen."""
        try:
            value = parse(msg)
        except InvalidInputError as exc:
            self.reject(name, str(exc))
            return None
        self.seen(name, stamp_of(value))
        return value

    def store(self, name: str, parse: Callable[[Any], _S], msg: Any, history: StampedHistory[_S]) -> _S | None:
        """:meth:`accept` a stamped record of input ``name`` and add it to ``history`` by its stamp ``t``."""
        value = self.accept(name, parse, msg, lambda v: v.t)
        if value is not None:
            history.add(value.t, value)
        return value

    def seen(self, name: str, stamp_s: float) -> None:
        """Record that input ``name`` delivered a usable message stamped ``stamp_s`` (s)."""
        with self._lock:
            self._last_stamp[name] = stamp_s

    def last_stamp(self, name: str) -> float | None:
        """Stamp (s) of the last usable message of ``name``."""
        return self._last_stamp.get(name)

    def reject(self, key: str, reason: str) -> None:
        """Count ``rejected_<key>`` and log ``reason`` (throttled per key)."""
        n = self.count(f"rejected_{key}")
        self._log(key, f"rejected input ({key}, {n} so far): {reason}", warn=True)

    def drop(self, key: str, reason: str) -> None:
        """Count ``dropped_<key>`` (work not done, e.g. nothing published this tick) and warn (throttled)."""
        n = self.count(f"dropped_{key}")
        self._log(key, f"{reason} ({key}, {n} so far)", warn=True)

    def note(self, key: str, text: str) -> None:
        """Count ``key`` for an expected, harmless event (e.g. idle before k_d) and log it at info, throttled."""
        n = self.count(key)
        self._log(key, f"{text} ({key}, {n} so far)", warn=False)

    def _log(self, key: str, text: str, *, warn: bool) -> None:
        now = time.monotonic()
        if now - self._last_log.get(key, -math.inf) < self.log_period_s:
            return
        self._last_log[key] = now
        log = logger(self.node)
        if warn:
            log.warning(text)
        else:
            log.info(text)

    def status(self) -> DiagnosticStatus:
        """The node's DiagnosticStatus now: counters, input ages (s, node clock) and a summary."""
        now = now_s(self.node)
        problems: list[str] = []
        values: list[KeyValue] = []
        ready = all(self._last_stamp.get(n) is not None for n, spec in self.inputs.items() if spec.required)
        values.append(KeyValue(key="inputs_ready", value=str(ready).lower()))  # every required input seen once
        for name, spec in self.inputs.items():
            stamp = self._last_stamp.get(name)
            if stamp is None:
                values.append(KeyValue(key=f"age_{name}_s", value="never"))
                if spec.required:
                    problems.append(f"{name} never received")
                continue
            age = now - stamp
            values.append(KeyValue(key=f"age_{name}_s", value=f"{age:.3f}"))
            fresh = age <= spec.max_age_s
            values.append(KeyValue(key=f"fresh_{name}", value=str(fresh).lower()))
            if spec.required and not fresh:
                problems.append(f"{name} stale ({age:.2f} s)")
        grown = [
            k
            for k, v in self.counters.items()
            if k.startswith(("rejected_", "dropped_")) and v > self._reported.get(k, 0)
        ]
        if grown:
            problems.append("new " + ", ".join(f"{k}={self.counters[k]}" for k in grown))
        values.extend(KeyValue(key=k, value=str(v)) for k, v in sorted(self.counters.items()))
        values.extend(KeyValue(key=k, value=v) for k, v in self._info.items())
        st = DiagnosticStatus()
        st.level = DiagnosticStatus.WARN if problems else DiagnosticStatus.OK
        st.name = node_status_name(self.node)  # fully qualified: /diagnostics is shared by namespaces
        st.hardware_id = "spiral_avoid"
        st.message = "; ".join(problems) if problems else "ok"
        st.values = values
        return st

    def publish(self) -> None:
        """Publish one DiagnosticArray with this node's status."""
        try:
            # The loop summary outside the lock: the loop's own thread (the sim's) takes it to count.
            loop = {} if self.loop is None else self.loop.summary()
            unheard = {name: n for name, n in self._unheard.check(time.monotonic()).items() if n}
            with self._lock:
                st = self.status()
                self._reported = dict(self.counters)
            st.values.extend(KeyValue(key=k, value=v) for k, v in loop.items())
            if unheard:
                st.values.extend(KeyValue(key=f"incompatible_publishers_{k}", value=str(n)) for k, n in unheard.items())
                st.level = DiagnosticStatus.WARN
                text = ", ".join(f"{n} publisher(s) of {k} not heard (QoS or type)" for k, n in unheard.items())
                st.message = text if st.message == "ok" else f"{st.message}; {text}"
            arr = DiagnosticArray()
            arr.header.stamp = self.node.get_clock().now().to_msg()
            arr.status = [st]
            self._pub.publish(arr)
        except Exception as exc:  # diagnostics must never take the node down
            self._log("diagnostics", f"cannot publish diagnostics: {exc}", warn=True)

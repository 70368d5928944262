"""The launcher's monitor: a node in the launcher process that follows the graph over ROS (:class:`Monitor`:
``/diagnostics``, mode, J_psi*, range, decision, the flight plot's series), the recording check
(:func:`recording_behind`, :func:`wait_for_recording`) and the live status line (:func:`status_line`).
rclpy is imported only when a monitor is made."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Mapping
from typing import Any

from spiral_avoid.launcher.config import MONITOR, RECORDER, SIM
from spiral_avoid.launcher.diagnostics import diag_float
from spiral_avoid.launcher.flight_plot import FlightSeries
from spiral_avoid.nodes.naming import ros_args, status_name


class Monitor:
    """A node in the launcher process that follows the graph (own rclpy context, no signal handlers).

    With ``collect_flight`` it also collects the :class:`FlightSeries` of the flight plot and reports
    on ``/diagnostics`` (status named after the node) so that the simulator can wait for it.
    """

    def __init__(self, *, node_name: str = MONITOR, collect_flight: bool = False, namespace: str = "") -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
        from geometry_msgs.msg import PoseStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.parameter import Parameter
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64, String

        from spiral_avoid.nodes import topics

        self.context = rclpy.Context()  # type: ignore[attr-defined]
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        # In the graph's namespace, on its sim clock (the remap applies to the TimeSource's /clock too).
        self.namespace = namespace
        self.node = Node(node_name, context=self.context, parameter_overrides=[Parameter("use_sim_time", value=True)],
                         cli_args=["--ros-args", *ros_args(namespace)] if namespace else None)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.diagnostics: dict[str, dict[str, str]] = {}
        self.diag_wall: dict[str, float] = {}
        self.mode = ""
        self.mode_sim_t: dict[str, float] = {}
        self.j_psi = math.nan
        self.min_j_psi = math.inf
        self.range_m = math.nan
        self.decision: dict[str, Any] | None = None
        self.reference_stamp: float | None = None
        self.encounter_json: str | None = None
        self.callbacks = 0
        """Messages handled (so :meth:`spin` can drain the queue)."""
        self.bad_states = 0
        """``/supervisor/state`` messages that did not parse (not plotted)."""
        self.flight: FlightSeries | None = FlightSeries() if collect_flight else None
        self.own_down: list[tuple[float, float]] = []
        """(stamp s, NED down m) of every ``/sim/own/pose``: the altitude after a node failure."""
        self._diag_pub: Any = None
        self._events_dropped = False
        self._next_report = 0.0
        self._flight_subs: list[Any] = []
        """Subscriptions the flight plot needs: the monitor reports (and the sim starts) once all are matched."""
        if self.flight is not None:
            # Deep queues: the poses come at the control rate and must all arrive.
            for topic, into in ((topics.TRUTH_OWN, self.flight.own), (topics.TRUTH_INTRUDER, self.flight.intruder)):
                self._flight_subs.append(self.node.create_subscription(
                    PoseStamped, topic.name, self._pose_cb(into), topics.stream_qos(topic, depth=200)
                ))
            self._flight_subs.append(self.node.create_subscription(
                JointState, topics.SUPERVISOR_STATE.name, self._on_state,
                topics.stream_qos(topics.SUPERVISOR_STATE, depth=200),
            ))
            self._diag_pub = self.node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS.name,
                                                        topics.qos_for(topics.DIAGNOSTICS))
        callbacks: tuple[tuple[Any, Any, Any], ...] = (
            (DiagnosticArray, topics.DIAGNOSTICS, self._on_diag),
            (String, topics.MODE, self._on_mode),
            (Float64, topics.J_PSI, self._on_j_psi),
            (Float64, topics.TRUTH_RANGE, self._on_range),
            (DiagnosticStatus, topics.DECISION, self._on_decision),
            (JointState, topics.REFERENCE, self._on_reference),
            (String, topics.ENCOUNTER, self._on_encounter),
        )
        self.node.create_subscription(PoseStamped, topics.TRUTH_OWN.name, self._on_own_pose,
                                      topics.stream_qos(topics.TRUTH_OWN, depth=50))
        for msg_type, topic, cb in callbacks:
            qos = topics.qos_for(topic) if topic.latched or not collect_flight else topics.stream_qos(topic, depth=200)
            if topic is topics.DIAGNOSTICS:  # deep: every vehicle of the domain reports on it, any publisher matches
                qos = topics.subscription_qos(topic, depth=200)
            self.node.create_subscription(msg_type, topic.name, cb, qos)

    # callbacks
    def _pose_cb(self, into: dict[int, tuple[float, float, float]]) -> Any:
        def cb(msg: Any) -> None:
            self.callbacks += 1
            st = msg.header.stamp
            p = msg.pose.position
            into[int(st.sec) * 1_000_000_000 + int(st.nanosec)] = (float(p.x), float(p.y), float(p.z))

        return cb

    def _on_own_pose(self, msg: Any) -> None:
        self.callbacks += 1
        st = msg.header.stamp
        self.own_down.append((float(st.sec) + 1e-9 * float(st.nanosec), float(msg.pose.position.z)))

    def _on_diag(self, msg: Any) -> None:
        self.callbacks += 1
        for st in msg.status:
            values = {str(kv.key): str(kv.value) for kv in st.values}
            values["_level"] = str(int.from_bytes(st.level, "little") if isinstance(st.level, bytes) else st.level)
            values["_message"] = str(st.message)
            name = self.local_name(str(st.name))
            if name is None:
                continue  # another namespace's node: /diagnostics is shared by every vehicle of the domain
            self.diagnostics[name] = values
            self.diag_wall[name] = time.monotonic()

    def local_name(self, status: str) -> str | None:
        """The node name of a ``/diagnostics`` status of this graph's namespace (``uav1/quadrotor_sim`` ->
        ``quadrotor_sim`` under ``/uav1``), None for a status of another namespace."""
        status = status.lstrip("/")
        prefix = status_name(self.namespace, "")
        if not prefix:
            return status
        return status[len(prefix):] if status.startswith(prefix) and "/" not in status[len(prefix):] else None

    def _on_mode(self, msg: Any) -> None:
        self.callbacks += 1
        self.mode = str(msg.data)
        self.mode_sim_t.setdefault(self.mode, self.sim_time_s())

    def _on_j_psi(self, msg: Any) -> None:
        self.callbacks += 1
        self.j_psi = float(msg.data)
        if math.isfinite(self.j_psi):
            self.min_j_psi = min(self.min_j_psi, self.j_psi)

    def _on_range(self, msg: Any) -> None:
        self.callbacks += 1
        self.range_m = float(msg.data)

    def _on_state(self, msg: Any) -> None:
        from spiral_avoid.core.errors import InvalidInputError
        from spiral_avoid.nodes.messages import parse_supervisor_state

        self.callbacks += 1
        try:
            _, k, mode, j_psi = parse_supervisor_state(msg)
        except InvalidInputError:
            self.bad_states += 1
            return
        if self.flight is not None:
            self.flight.states[k] = (mode.value, j_psi)

    def _on_decision(self, msg: Any) -> None:
        self.callbacks += 1
        values = {str(kv.key): str(kv.value) for kv in msg.values}
        self.decision = {"explanation": str(msg.message), **values}

    def _on_reference(self, msg: Any) -> None:
        self.callbacks += 1
        self.reference_stamp = float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)

    def _on_encounter(self, msg: Any) -> None:
        self.callbacks += 1
        self.encounter_json = str(msg.data)

    # queries
    def spin(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for a message, then handle whatever else is queued (bounded).

        The first call drops the QoS event handlers of what the monitor (or a subclass) subscribed in
        its constructor: it shares the graph's cores (:mod:`spiral_avoid.nodes.qos_events`).
        """
        if not self._events_dropped:
            from spiral_avoid.nodes.qos_events import drop_qos_event_handlers

            self._events_dropped = True
            drop_qos_event_handlers(self.node)
        self.executor.spin_once(timeout_sec=timeout_s)
        for _ in range(500):
            n = self.callbacks
            self.executor.spin_once(timeout_sec=0.0)
            if self.callbacks == n:
                break
        if self._diag_pub is not None and time.monotonic() >= self._next_report:
            self._next_report = time.monotonic() + 0.1
            if all(s.get_publisher_count() > 0 for s in self._flight_subs):
                self._next_report += 0.4
                self._report()

    def _report(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        assert self.flight is not None
        st = DiagnosticStatus(level=DiagnosticStatus.OK, name=status_name(self.namespace, self.node.get_name()),
                              hardware_id="spiral_avoid", message="launcher monitor")
        st.values = [KeyValue(key="poses", value=str(len(self.flight.own)))]
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.node.get_clock().now().to_msg()
        self._diag_pub.publish(arr)

    def sim_time_s(self) -> float:
        return float(self.node.get_clock().now().nanoseconds) * 1e-9

    def sim(self) -> dict[str, str]:
        return self.diagnostics.get(SIM, {})

    def reported(self) -> set[str]:
        return set(self.diagnostics)

    def close(self) -> None:
        import rclpy

        with contextlib.suppress(Exception):
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)  # type: ignore[attr-defined]


def sim_data_counts(namespace: str = "") -> list[tuple[str, str]]:
    """The sim's data topics (fully qualified in ``namespace``, as the recorder names them) and the key of
    its ``/diagnostics`` status counting what it published on each."""
    from spiral_avoid.nodes import topics

    per_instant = (topics.TRUTH_OWN, topics.TRUTH_INTRUDER, topics.TRUTH_RANGE)
    ns = namespace or "/"
    return [(t.resolved(ns), "instants") for t in per_instant] + [
        (topics.CAMERA_BEARING.resolved(ns), "frames"), (topics.CAMERA_ANGULAR_SIZE.resolved(ns), "sizes")]


def recording_behind(sim: Mapping[str, str], recorder: Mapping[str, str], namespace: str = "") -> list[str]:
    """Sim topics of which the recorder's report (``count:<topic>``) has fewer messages than the sim's
    report says it published (:func:`sim_data_counts`); every one when either report is missing."""
    from spiral_avoid.bags.recorder import COUNT_KEY

    behind = []
    for topic, key in sim_data_counts(namespace):
        published, written = sim.get(key, ""), recorder.get(COUNT_KEY + topic, "0")
        if not (published.isdigit() and written.isdigit() and int(written) >= int(published)):
            behind.append(topic)
    return behind


def wait_for_recording(mon: Monitor, timeout_s: float, stop: Callable[[], bool] = lambda: False) -> list[str]:
    """Spin ``mon`` until the recorder has written every message the sim published (at most ``timeout_s``
    of wall time, or until ``stop()``); returns the topics still behind (see :func:`recording_behind`)."""
    deadline = time.monotonic() + timeout_s
    while True:
        behind = recording_behind(mon.sim(), mon.diagnostics.get(RECORDER, {}), getattr(mon, "namespace", ""))
        if not behind or time.monotonic() >= deadline or stop():
            return behind
        mon.spin(0.05)


def status_line(mon: Monitor, fly_s: float) -> str:
    """The live status line: sim phase, encounter time (s) of the flight's ``fly_s``, modes, range (m), J_psi*."""
    sim = mon.sim()
    phase = sim.get("phase", "starting")
    start = diag_float(sim, "encounter_start_s")
    t_enc = mon.sim_time_s() - start if start is not None else 0.0
    rng = f"{mon.range_m:6.2f} m" if math.isfinite(mon.range_m) else "   -   "
    jp = f"{mon.j_psi:7.3f}" if math.isfinite(mon.j_psi) else "   -   "
    return (
        f"[{phase:>17}] t={t_enc:6.2f}/{fly_s:.1f} s  autopilot={sim.get('mode', '-'):8} "
        f"supervisor={mon.mode or '-':9} range={rng}  J_psi*={jp}"
    )

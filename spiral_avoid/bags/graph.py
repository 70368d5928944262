"""Graph replay: publish a bag's inputs under ``/clock`` into the running avoidance nodes.

The nodes (``feature_ingest``, ``avoidance_decision``, ``vpc_controller``,
``resolution_supervisor``) must run with ``use_sim_time`` and must be freshly started (the
decision is taken once per node lifetime); ``start_nodes=True`` starts them as child processes
and stops them afterwards. No simulator or MAVLink bridge may run: they publish the same inputs.

Timing: sim time is the inputs' header-stamp time base. For each control step ``t_k = k T_s``
the replayer publishes the recorded input messages stamped in ``(t_{k-1}, t_k]`` (the original
CDR bytes; attitude, velocity and the apparent size, when the bag has sizes, before the camera
frame of the same stamp), waits until
``feature_ingest`` has published the features of a frame among them (and, for the first ready
features, until ``avoidance_decision`` has published the reference), then publishes
``/clock = t_k``, which runs the nodes' control timers, and waits until the supervisor's setpoint
(and, once avoiding, the VPC output) of ``t_k`` has arrived. Each wait is bounded by 0.25 s of
wall time. Wall-clock pacing is ``(t_k - t_0) / rate``; a graph slower than that slows the
replay down (lock step) rather than dropping steps. Everything the nodes publish is captured;
its log time in the output bag is its header stamp, or the replay clock when it arrived for
unstamped messages.

Differences from offline replay come from the graph's concurrency and the nodes' own conventions:
the supervisor waits for the VPC output of its own step only up to ``vpc_output_wait_s`` (then it
uses the previous step's, and the report says how often; ``start_nodes`` sets it to
:data:`SUPERVISOR_WAIT_S`, nodes started by the user keep their own), the VPC's features are
predicted from the frame's stamp, and regular control's heading hold starts at the node's first
tick. Expect the same decision and ``k_d``, ``k_s`` within a few steps, and setpoints within the
tolerance stated in the test suite (while avoiding, the offline setpoint of the same step to
rounding, also with a loaded machine).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from spiral_avoid.bags.offline import Inputs, ReplayInputError, stamp_ns
from spiral_avoid.bags.reader import Bag
from spiral_avoid.bags.report import Outputs
from spiral_avoid.launcher.processes import Child, start_child, stop_children
from spiral_avoid.nodes import topics

NODE_MODULES = ("feature_ingest", "avoidance_decision", "vpc_controller", "resolution_supervisor")
STEP_WAIT_S = 0.25
SUPERVISOR_WAIT_S = 0.2
"""``vpc_output_wait_s`` of the supervisor that ``start_nodes`` starts (s of wall time).

The replay paces ``/clock`` itself and waits for each step's outputs, so the supervisor may wait
for the VPC output of its own step much longer than in flight (half a control period); kept below
:data:`STEP_WAIT_S` so that the supervisor, not the replayer, gives up first."""
# Subscriptions the four nodes make on the replayed topics (see each node's docstring).
EXPECTED_SUBSCRIBERS = {topics.CAMERA_BEARING.name: 1, topics.ATTITUDE.name: 3, topics.VELOCITY.name: 3}
SIZE_SUBSCRIBERS = 1
"""Subscriptions on ``/camera/angular_size`` (feature_ingest), awaited when the bag has sizes."""
EXPECTED_PUBLISHERS = (topics.FEATURES.name, topics.REFERENCE.name, topics.SETPOINT.name, topics.MODE.name)


@dataclass
class GraphResult:
    """What the graph published during the replay."""

    outputs: Outputs
    messages: list[tuple[int, str, Any]]
    decision: dict[str, Any] | None
    features: int
    problems: list[str] = field(default_factory=list)
    supervisor_waits_expired: int = 0
    """Steps the supervisor flew with the previous step's VPC output: its ``vpc_output_waits_expired``
    counter as last reported on its 1 Hz ``/diagnostics`` (so a ``settle_s`` under 1 s may miss the
    last second; the nodes are fresh for each replay, so the count is this replay's)."""


def start_node_processes(*, overtaking: bool | None, params_files: Sequence[str] = ()) -> list[Child]:
    """Start the four avoidance nodes (``use_sim_time``) as child processes; stdout/stderr discarded.

    Started by the launcher's process launcher (:func:`spiral_avoid.launcher.processes.start_child`): each in
    its own session with ``PR_SET_PDEATHSIG``, so none outlives this process. ``overtaking`` True or False is
    avoidance_decision's manual override; None leaves it to the image cue.
    """
    procs: list[Child] = []
    for name in NODE_MODULES:
        ros_args = ["--ros-args", "-p", "use_sim_time:=true"]
        for f in params_files:
            ros_args += ["--params-file", str(f)]
        if name == "avoidance_decision" and overtaking is not None:
            ros_args += ["-p", "overtaking_override:=true", "-p", f"overtaking:={str(overtaking).lower()}"]
        if name == "resolution_supervisor":
            ros_args += ["-p", f"vpc_output_wait_s:={SUPERVISOR_WAIT_S}"]
        procs.append(start_child(name, [sys.executable, "-m", f"spiral_avoid.nodes.{name}", *ros_args],
                                 env=dict(os.environ), log_path=None))
    return procs


def stop_node_processes(procs: Sequence[Child], *, timeout_s: float = 5.0) -> None:
    """The launcher's stop sequence (:func:`spiral_avoid.launcher.processes.stop_children`): SIGCONT, SIGINT to
    each child's process group, up to ``timeout_s`` (wall s), then SIGTERM, then SIGKILL."""
    stop_children(procs, grace_s=timeout_s)


def _decision_dict(msg: Any) -> dict[str, Any]:
    values = {kv.key: kv.value for kv in msg.values}
    out: dict[str, Any] = {k: values.get(k) for k in
                           ("branch", "colatitude_branch", "azimuth_branch", "colatitude_rule", "azimuth_rule")}
    out["explanation"] = msg.message
    for k in ("overtaking", "overtaking_source", "overtaking_reason"):
        out[k] = values.get(k)
    for k in ("sigma_ref", "gamma_ref", "psi_kd"):
        try:
            out[k] = float(values[k])
        except (KeyError, ValueError):
            out[k] = None
    return out


def replay_graph(inputs: Inputs, bag: Bag, *, dt: float, rate: float = 1.0, start_nodes: bool = False,  # noqa: C901, PLR0915 (over the size limits: to be split)
                 settle_s: float = 2.0, discovery_timeout_s: float = 30.0, overtaking: bool | None = None,
                 params_files: Sequence[str] = ()) -> GraphResult:
    """Replay ``inputs`` through the running graph (see the module docstring); ``overtaking`` True or False
    is the manual override of nodes started here (``start_nodes``), None the image cue."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.utilities import try_shutdown
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, String

    from spiral_avoid.bags.schemas import msg_class
    from spiral_avoid.core.errors import InvalidInputError
    from spiral_avoid.nodes.messages import parse_supervisor_state
    from spiral_avoid.nodes.stamps import time_msg

    if not rate > 0.0 or not math.isfinite(rate):
        raise ReplayInputError(f"--rate must be a positive number, got {rate}")
    _ = bag
    procs = start_node_processes(overtaking=overtaking, params_files=params_files) if start_nodes else []
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    node = rclpy.create_node("spiral_avoid_replay", context=ctx)
    lock = threading.Lock()
    state: dict[str, Any] = {"clock_ns": 0, "last_feature_ns": -1, "last_feature_ready": False,
                             "last_setpoint_ns": -1, "last_vpc_ns": -1, "waits_expired": 0}
    captured: list[tuple[int, str, Any]] = []
    out = Outputs()
    decision: dict[str, Any] | None = None
    features = 0
    problems: list[str] = []
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    stop = threading.Event()
    try:
        clock_pub = node.create_publisher(Clock, topics.CLOCK.name, topics.qos_for(topics.CLOCK))
        pubs = {t.name: node.create_publisher(msg_class(t.type_name), t.name, topics.qos_for(t))
                for t in (topics.CAMERA_BEARING, topics.ATTITUDE, topics.VELOCITY, topics.CAMERA_ANGULAR_SIZE)}
        expected = dict(EXPECTED_SUBSCRIBERS)
        if inputs.sizes:
            expected[topics.CAMERA_ANGULAR_SIZE.name] = SIZE_SUBSCRIBERS

        def keep(topic: str, msg: Any, stamped: bool) -> None:
            with lock:
                ns = stamp_ns(msg, state["clock_ns"]) if stamped else state["clock_ns"]
                captured.append((ns, topic, msg))

        def on_features(msg: JointState) -> None:
            nonlocal features
            keep(topics.FEATURES.root_name, msg, True)
            with lock:
                features += 1
                state["last_feature_ns"] = stamp_ns(msg, 0)
                state["last_feature_ready"] = len(msg.effort) > 0 and msg.effort[0] >= 0.5

        def on_reference(msg: JointState) -> None:
            keep(topics.REFERENCE.root_name, msg, True)
            with lock:
                if out.k_d is None:
                    out.k_d = round(stamp_ns(msg, 0) / (dt * 1e9))

        def on_decision(msg: DiagnosticStatus) -> None:
            nonlocal decision
            keep(topics.DECISION.root_name, msg, False)
            with lock:
                if decision is None:
                    decision = _decision_dict(msg)
                    out.decision_branch = decision["branch"]
                    out.explanation = msg.message

        def on_mode(msg: String) -> None:
            keep(topics.MODE.root_name, msg, False)

        def on_state(msg: JointState) -> None:  # mode changes and k_s on their own step (the state is stamped)
            keep(topics.SUPERVISOR_STATE.root_name, msg, True)
            try:
                _, k, mode, _ = parse_supervisor_state(msg)
            except InvalidInputError:
                return
            with lock:
                if not out.mode_changes or out.mode_changes[-1][1] != mode.value:
                    out.mode_changes.append((k, mode.value))
                if mode.value == "resolved" and out.k_s is None:
                    out.k_s = k

        def on_setpoint(msg: JointState) -> None:
            keep(topics.SETPOINT.root_name, msg, True)
            if len(msg.position) >= 2:
                with lock:
                    k = round(stamp_ns(msg, 0) / (dt * 1e9))
                    out.setpoints[k] = (float(msg.position[0]), float(msg.position[1]))
                    out.setpoint_sources[k] = msg.header.frame_id
            with lock:
                state["last_setpoint_ns"] = max(state["last_setpoint_ns"], stamp_ns(msg, 0))

        def on_vpc_output(msg: JointState) -> None:
            keep(topics.VPC_OUTPUT.root_name, msg, True)
            with lock:
                state["last_vpc_ns"] = max(state["last_vpc_ns"], stamp_ns(msg, 0))

        def on_j_psi(msg: Float64) -> None:
            keep(topics.J_PSI.root_name, msg, False)

        def on_diagnostics(msg: DiagnosticArray) -> None:
            for st in msg.status:
                if st.name == "resolution_supervisor":
                    for kv in st.values:
                        if kv.key == "k_s":
                            with lock, contextlib.suppress(ValueError):
                                out.k_s = int(kv.value)
                        elif kv.key == "vpc_output_waits_expired":
                            with lock, contextlib.suppress(ValueError):
                                state["waits_expired"] = int(kv.value)

        subs = (
            (JointState, topics.FEATURES, on_features), (JointState, topics.REFERENCE, on_reference),
            (DiagnosticStatus, topics.DECISION, on_decision), (String, topics.MODE, on_mode),
            (JointState, topics.SETPOINT, on_setpoint), (Float64, topics.J_PSI, on_j_psi),
            (JointState, topics.VPC_OUTPUT, on_vpc_output), (JointState, topics.SUPERVISOR_STATE, on_state),
            (DiagnosticArray, topics.DIAGNOSTICS, on_diagnostics),
        )
        for cls, t, cb in subs:
            node.create_subscription(cls, t.name, cb, topics.qos_for(t))
        spinner = threading.Thread(target=lambda: _spin(executor, stop), daemon=True)
        spinner.start()

        t_first = inputs.first_ns
        dt_ns = round(dt * 1e9)
        k0 = -(-t_first // dt_ns)
        k_end = inputs.last_ns // dt_ns

        def publish_clock(ns: int) -> None:
            with lock:
                state["clock_ns"] = ns
            clock_pub.publish(Clock(clock=time_msg(ns * 1e-9)))

        deadline = time.monotonic() + discovery_timeout_s
        start_ns = max(0, (k0 - 1) * dt_ns)
        while True:
            publish_clock(start_ns)
            missing = [n for n, want in expected.items() if pubs[n].get_subscription_count() < want]
            missing += [f"a publisher of {n}" for n in EXPECTED_PUBLISHERS if node.count_publishers(n) < 1]
            if not missing:
                break
            for p in procs:
                if p.poll() is not None:
                    raise ReplayInputError(f"a node started for the replay exited with status {p.exit_code}")
            if time.monotonic() > deadline:
                raise ReplayInputError(
                    f"no running avoidance graph after {discovery_timeout_s:g} s (missing: {', '.join(missing)}); "
                    "start the nodes with use_sim_time:=true or pass --start-nodes"
                )
            time.sleep(0.1)
        time.sleep(0.5)  # let the nodes' clocks and latched subscriptions settle

        # At equal stamps the attitude, velocity and size go first, so a frame finds its attitude and size.
        streams = [(ns, 0, topics.ATTITUDE.name, m.data) for ns, _, m in inputs.attitudes]
        streams += [(ns, 1, topics.VELOCITY.name, m.data) for ns, _, m in inputs.velocities]
        streams += [(ns, 2, topics.CAMERA_ANGULAR_SIZE.name, m.data) for ns, _, m in inputs.sizes]
        streams += [(ns, 3, topics.CAMERA_BEARING.name, m.data) for ns, _, m in inputs.bearings]
        streams.sort(key=lambda e: (e[0], e[1]))
        si = 0
        wall0 = time.monotonic()
        for k in range(k0, k_end + 1):
            t_ns = k * dt_ns
            target = wall0 + (t_ns - k0 * dt_ns) * 1e-9 / rate
            delay = target - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            frame_ns: int | None = None
            while si < len(streams) and streams[si][0] <= t_ns:
                ns, _, topic, data = streams[si]
                si += 1
                pubs[topic].publish(data)
                if topic == topics.CAMERA_BEARING.name:
                    frame_ns = ns
            if frame_ns is not None:
                fns = frame_ns
                _wait(lambda fns=fns: bool(state["last_feature_ns"] >= fns), lock)
                if state["last_feature_ready"] and out.k_d is None:
                    _wait(lambda: out.k_d is not None, lock)
            publish_clock(t_ns)
            _wait(lambda t_ns=t_ns: bool(state["last_setpoint_ns"] >= t_ns), lock)
            if out.k_d is not None:
                _wait(lambda t_ns=t_ns: bool(state["last_vpc_ns"] >= t_ns), lock)
        time.sleep(max(0.0, settle_s))
    finally:
        stop.set()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()  # type: ignore[no-untyped-call]
        try_shutdown(context=ctx)
        if procs:
            stop_node_processes(procs)
    if decision is None and inputs.bearings:
        problems.append("the graph published no decision")
    if state["waits_expired"]:
        problems.append(f"the supervisor's wait for the VPC output of its own step expired {state['waits_expired']} "
                        "time(s): those steps flew the previous step's VPC command (a loaded machine)")
    captured.sort(key=lambda e: e[0])
    return GraphResult(outputs=out, messages=captured, decision=decision, features=features, problems=problems,
                       supervisor_waits_expired=int(state["waits_expired"]))


def _wait(cond: Any, lock: threading.Lock, timeout_s: float = STEP_WAIT_S) -> bool:
    """Poll ``cond()`` (under ``lock``) until true or ``timeout_s`` of wall time passed."""
    end = time.monotonic() + timeout_s
    while True:
        with lock:
            if cond():
                return True
        if time.monotonic() >= end:
            return False
        time.sleep(0.0002)


def _spin(executor: Any, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            executor.spin_once(timeout_sec=0.05)
        except Exception:  # context shut down while spinning
            return

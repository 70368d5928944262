"""Shared helpers of the node tests (tier 2 of DESIGN.md section 6).

Importing this module isolates the test process on the network: discovery stays on localhost and
the process claims a ROS domain of its own (from its pid, skipping domains another test process
holds a lock on), so parallel runs never cross-talk; child processes inherit it.
Each test builds a :class:`Harness`: a private ``rclpy`` ``Context``, one executor holding the
node(s) under test and a probe node, a ``/clock`` publisher for sim time, and spin-until-deadline
helpers (no bare sleeps). ``close()`` (or leaving the ``with`` block) shuts the context down.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import rclpy
from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import TwistStamped, Vector3Stamped
from rclpy.executors import Executor, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Imu, JointState

from spiral_avoid.core.geometry import quaternion_from_euler
from spiral_avoid.domain_lock import claim_domain
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.stamps import time_msg

# Read by rclpy.init (not at import): set before any context of this process is initialised.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; would conflict with the range above
os.environ["ROS_DOMAIN_ID"] = str(claim_domain())


def sim_time_overrides(**params: Any) -> list[Parameter]:
    """``parameter_overrides`` for a node under test: ``use_sim_time`` on plus ``params``."""
    return [Parameter("use_sim_time", value=True), *(Parameter(k, value=v) for k, v in params.items())]


class Harness:
    """A private context, an executor, a probe node and a sim clock; use as a context manager."""

    def __init__(self, *, multithreaded: bool = False) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.executor: Executor = (
            MultiThreadedExecutor(num_threads=3, context=self.context)
            if multithreaded
            else SingleThreadedExecutor(context=self.context)
        )
        # A MultiThreadedExecutor's spin_once returns once a callback is *submitted* to its pool and is
        # not woken when it completes, so poll it with a short timeout; a single-threaded one blocks
        # until there is work, a longer timeout costs nothing there.
        self._poll_s = 0.001 if multithreaded else 0.02
        # GIL hand-offs between the pool threads and this one wait up to the switch interval (5 ms by
        # default): shorten it while a multi-threaded harness runs, as ``vpc_controller --multithreaded`` does.
        self._switch_interval = sys.getswitchinterval()
        if multithreaded:
            sys.setswitchinterval(2e-4)
        self.nodes: list[Node] = []
        self.probe = self.add(Node("test_probe", context=self.context))
        self._clock_pub = self.probe.create_publisher(Clock, topics.CLOCK.name, topics.qos_for(topics.CLOCK))
        self.sim_time = 0.0
        self._pubs: dict[str, Any] = {}

    # --- lifecycle ---------------------------------------------------------------------------

    def add(self, node: Node) -> Node:
        """Add ``node`` to the executor (the harness destroys it at the end)."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def close(self) -> None:
        """Destroy every node, stop the executor and shut the context down."""
        try:
            # Jazzy's Executor.shutdown does not wait for callbacks still queued or running in a
            # MultiThreadedExecutor's pool (its wait is skipped once the flag is set), and such a
            # callback then trips over the destroyed guard condition ("cannot use Destroyable ...").
            # Nothing submits work while the test is not spinning, so drain the pool first.
            pool = getattr(self.executor, "_executor", None)
            if pool is not None:
                pool.shutdown(wait=True)
            self.executor.shutdown(timeout_sec=2.0)
            for node in reversed(self.nodes):
                node.destroy_node()
        finally:
            rclpy.try_shutdown(context=self.context)
            sys.setswitchinterval(self._switch_interval)

    def __enter__(self) -> Harness:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- spinning ----------------------------------------------------------------------------

    def spin_until(self, predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
        """Spin until ``predicate()`` is true or ``timeout_s`` of wall time passed; returns the predicate."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            left = deadline - time.monotonic()
            if left <= 0.0:
                return predicate()
            self.executor.spin_once(timeout_sec=min(self._poll_s, left))
        return True

    def spin_for(self, duration_s: float) -> None:
        """Spin for ``duration_s`` of wall time (to show that something does *not* arrive)."""
        deadline = time.monotonic() + duration_s
        while (left := deadline - time.monotonic()) > 0.0:
            self.executor.spin_once(timeout_sec=min(self._poll_s, left))

    # --- sim time ----------------------------------------------------------------------------

    def set_time(self, t: float, *, wait_for: Sequence[Node] = (), timeout_s: float = 2.0) -> None:
        """Publish ``/clock`` = ``t`` (s) and spin until every node in ``wait_for`` sees it."""
        self.sim_time = t
        msg = Clock()
        msg.clock = time_msg(t)
        self._clock_pub.publish(msg)
        target_ns = round(t * 1e9)
        ok = self.spin_until(
            lambda: all(n.get_clock().now().nanoseconds >= target_ns for n in wait_for), timeout_s=timeout_s
        )
        if not ok:
            raise AssertionError(f"nodes did not receive /clock = {t:.3f} s within {timeout_s} s")

    # --- probe publishers and subscribers ----------------------------------------------------

    def publisher(self, topic: topics.Topic, msg_type: Any) -> Any:
        """The probe's publisher of ``topic`` (created once, with the contract's QoS)."""
        if topic.name not in self._pubs:
            pub = self.probe.create_publisher(msg_type, topic.name, topics.qos_for(topic))
            self._pubs[topic.name] = pub
            # matching is asynchronous even inside one participant: give it a moment before the first message
            self.spin_until(lambda: pub.get_subscription_count() > 0, timeout_s=1.0)
        return self._pubs[topic.name]

    def collect(self, topic: topics.Topic, msg_type: Any, *, node: Node | None = None) -> list[Any]:
        """Subscribe (on the probe, or ``node``) and return the list every received message is appended to."""
        received: list[Any] = []
        (node or self.probe).create_subscription(msg_type, topic.name, received.append, topics.qos_for(topic))
        return received

    def wait_for_subscribers(self, topic: topics.Topic, count: int = 1, timeout_s: float = 5.0) -> None:
        """Spin until the probe's publisher of ``topic`` is matched by ``count`` subscriptions."""
        pub = self._pubs[topic.name]
        if not self.spin_until(lambda: pub.get_subscription_count() >= count, timeout_s):
            raise AssertionError(f"no subscriber matched {topic.name} within {timeout_s} s")

    # --- message builders --------------------------------------------------------------------

    def publish_attitude(
        self, t: float, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0, yaw_rate: float = 0.0
    ) -> None:
        """ATTITUDE (Imu): orientation of body FRD w.r.t. NED from ZYX Euler angles (rad), stamp ``t``."""
        msg = Imu()
        msg.header.stamp = time_msg(t)
        msg.header.frame_id = topics.BODY_FRAME
        q = quaternion_from_euler(roll, pitch, yaw)
        msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = q
        msg.angular_velocity.z = yaw_rate
        self.publisher(topics.ATTITUDE, Imu).publish(msg)

    def publish_velocity(self, t: float, z_dot: float = 0.0) -> None:
        """VELOCITY (TwistStamped, NED), stamp ``t``."""
        msg = TwistStamped()
        msg.header.stamp = time_msg(t)
        msg.header.frame_id = topics.WORLD_FRAME
        msg.twist.linear.x = 0.1
        msg.twist.linear.z = z_dot
        self.publisher(topics.VELOCITY, TwistStamped).publish(msg)

    def publish_bearing(self, t: float, p: Iterable[float]) -> None:
        """CAMERA_BEARING (Vector3Stamped in the camera frame), stamp ``t``."""
        msg = Vector3Stamped()
        msg.header.stamp = time_msg(t)
        msg.header.frame_id = topics.CAMERA_FRAME
        msg.vector.x, msg.vector.y, msg.vector.z = (float(v) for v in p)
        self.publisher(topics.CAMERA_BEARING, Vector3Stamped).publish(msg)

    def publish_features(
        self,
        t: float,
        sigma: float,
        gamma: float,
        sigma_dot: float,
        gamma_dot: float,
        *,
        ready: bool = True,
        decision_rates: tuple[float, float] | None = None,
    ) -> None:
        """FEATURES (JointState) as feature_ingest publishes them, stamp ``t``.

        ``decision_rates`` (the slow filter's rates in ``effort[2:4]``) default to the given rates;
        NaN values are written as given (to test rejection).
        """
        msg = JointState()
        msg.header.stamp = time_msg(t)
        msg.name = list(topics.FEATURE_NAMES)
        msg.position = [sigma, gamma]
        msg.velocity = [sigma_dot, gamma_dot]
        d = decision_rates if decision_rates is not None else (sigma_dot, gamma_dot)
        msg.effort = [1.0 if ready else 0.0, 12.0, d[0], d[1], 0.03]
        self.publisher(topics.FEATURES, JointState).publish(msg)

    def publish_reference(self, t: float, sigma_ref: float, gamma_ref: float, psi_kd: float) -> None:
        """REFERENCE (JointState, latched) as avoidance_decision publishes it, stamp ``t`` = time of k_d."""
        msg = JointState()
        msg.header.stamp = time_msg(t)
        msg.name = list(topics.REFERENCE_NAMES)
        msg.position = [sigma_ref, gamma_ref, psi_kd]
        self.publisher(topics.REFERENCE, JointState).publish(msg)


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def start_and_interrupt(
    module: str, node_name: str, *, args: Sequence[str] = (), timeout_s: float = 30.0
) -> tuple[int, str]:
    """Run ``python -m module``, wait until ``node_name`` reports on /diagnostics, send SIGINT.

    Waiting for its diagnostics (not just for the name in the graph) means the node is fully
    constructed and spinning. Returns the exit status and the combined output. The child inherits
    this process's ROS domain.
    """
    cmd = [sys.executable, "-m", module, *args, "--ros-args", "-p", "diagnostics_period_s:=0.2"]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        with Harness() as h:
            diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
            up = h.spin_until(lambda: node_status(diags, node_name) is not None or proc.poll() is not None, timeout_s)
        if proc.poll() is None:
            if not up:
                raise AssertionError(f"{module}: node '{node_name}' did not report within {timeout_s} s")
            proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, out


def run_to_exit(module: str, *, args: Sequence[str] = (), timeout_s: float = 30.0) -> tuple[int, str]:
    """Run ``python -m module args`` to completion; returns the exit status and the combined output."""
    r = subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=ROOT,
        env=dict(os.environ),
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    return r.returncode, r.stdout + r.stderr


def stamp_s(stamp: TimeMsg) -> float:
    """builtin_interfaces/Time -> seconds."""
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def joint_values(msg: JointState) -> dict[str, float]:
    """``{name: position}`` of a JointState."""
    return dict(zip(msg.name, msg.position, strict=True))


def node_status(arrays: Sequence[DiagnosticArray], node_name: str) -> DiagnosticStatus | None:
    """The latest DiagnosticStatus of ``node_name`` in the received /diagnostics messages."""
    for arr in reversed(arrays):
        for st in arr.status:
            if st.name == node_name:
                return st
    return None


def status_value(status: DiagnosticStatus | None, key: str, default: str = "") -> str:
    """The value of ``key`` in a DiagnosticStatus (``default`` if absent or no status)."""
    if status is None:
        return default
    for kv in status.values:
        if kv.key == key:
            return str(kv.value)
    return default


def counter(arrays: Sequence[DiagnosticArray], node_name: str, key: str) -> int:
    """Integer counter ``key`` of ``node_name`` from the latest diagnostics (0 when absent)."""
    v = status_value(node_status(arrays, node_name), key, "0")
    return int(v) if v.lstrip("-").isdigit() else 0


def all_finite(values: Iterable[float]) -> bool:
    """True when every value is finite."""
    return all(math.isfinite(v) for v in values)

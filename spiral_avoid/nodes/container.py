"""``container`` (``ros2 run spiral_avoid container``): several of the graph's nodes in one process.

``python -m spiral_avoid.nodes.container --nodes feature_ingest,avoidance_decision [--executor
single|multi] --ros-args ...``

What an rclcpp component container is to C++ nodes: the named nodes are built in this one process
and spun by one executor, and they still talk over rclpy topics, so the topic contract, bags and
tools see exactly what separate processes publish. With the single-threaded executor, as rclcpp's
intra-process communication does, a topic published by a member reaches the other members as the
message object itself, on DDS for everyone else (:mod:`.intra_process`: the VPC tick, the
supervisor's step and the bridge's send then run in one callback), and the members share one
``/clock`` subscription. The executor serves the control path first (:data:`CONTROL_PATH`). Each
node behaves as under :func:`~spiral_avoid.nodes.common.run_node`:

* the ROS arguments are the same for every node, and rcl applies them per node name: a
  ``--params-file`` section ``vpc_controller:`` (or ``/uav1/vpc_controller:``) reaches that node only,
  ``-p key:=v`` every node, ``-p vpc_controller:key:=v`` only that one;
* the start-up checks are :func:`run_node`'s (parameter files, the ROS arguments, each node's types,
  ranges, unknown keys and cross-checks): a refusal is one ``[ERROR] <node>: ...`` line, exit status 2;
* SIGINT / SIGTERM stop every node (each destroyed, its loop trace closed), exit status 0.

Scheduling (``realtime_priority``): a process has one scheduling policy for all its threads, so the
container runs at the *highest* priority any of its nodes asks for (each node's ``scheduling``
diagnostic says what the process got).

A callback that raises: the container is one failure domain, as an rclcpp component container is. The
exception is logged with the name of the node whose callback raised (found in the traceback) and
every node of the container stops, exit status 1: the launcher then reports each of them as died, and
nothing keeps running silently without the node that failed (a node that merely went quiet would
look alive to its peers' heartbeat watch for a while).

Executors: ``single`` (default: rclpy's ``SingleThreadedExecutor``) or ``multi``
(``MultiThreadedExecutor``, 2 threads). rclpy's ``rclpy.experimental.EventsExecutor`` was tried and is
not offered: with the pinned rclpy (Jazzy wheels) and these four avoidance nodes it served the first
timer tick, then spun at ~80 % of a core serving nothing and ignored SIGTERM and SIGINT (SIGKILL
needed); its timers manager does not support a simulated clock (ros2/rclcpp#2457), and every timer
of the graph runs on sim time. ``python -m spiral_avoid.bench.graph --compare-compose`` measures the rest.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import sys
import traceback
import types
from collections.abc import Callable, Sequence
from typing import Any

import rclpy
import rclpy.utilities
from rclpy.context import Context
from rclpy.executors import (
    Executor,
    ExternalShutdownException,
    MultiThreadedExecutor,
    SingleThreadedExecutor,
)
from rclpy.node import Node
from rclpy.utilities import try_shutdown

from spiral_avoid.nodes import intra_process, realtime
from spiral_avoid.nodes.common import (
    ROS_ARGS,
    SHUTDOWN_AFTER_SIGNAL_S,
    START_ERRORS,
    STOP,
    NodeConfigError,
    check_overrides,
    init_ros,
    refuse,
    schedule_node,
    shutdown_follows,
)
from spiral_avoid.nodes.intra_process import IntraProcess

CONTAINER_NAME = "spiral_avoid_container"
"""What the container's own messages are signed with (it is no node)."""
NODE_CLASSES: dict[str, tuple[str, str]] = {
    "quadrotor_sim": ("spiral_avoid.nodes.quadrotor_sim", "QuadrotorSimNode"),
    "mavlink_bridge": ("spiral_avoid.nodes.mavlink_bridge", "MavlinkBridgeNode"),
    "feature_ingest": ("spiral_avoid.nodes.feature_ingest", "FeatureIngestNode"),
    "avoidance_decision": ("spiral_avoid.nodes.avoidance_decision", "AvoidanceDecisionNode"),
    "vpc_controller": ("spiral_avoid.nodes.vpc_controller", "VPCControllerNode"),
    "resolution_supervisor": ("spiral_avoid.nodes.resolution_supervisor", "ResolutionSupervisorNode"),
}
"""Every node the container can host: name -> (module, class); imported only when asked for."""
EXECUTORS = ("single", "multi")
CALLBACK_FAILED_EXIT = 1


class ContainerArgumentError(NodeConfigError):
    """A container argument (before ``--ros-args``) is refused."""


def parse_nodes(spec: str) -> list[str]:
    """``a,b,c`` -> the node names, validated (known, each once, at least one); raises ContainerArgumentError."""
    names = [n.strip() for n in spec.split(",")]
    if not spec.strip() or any(not n for n in names):
        raise ContainerArgumentError(f"--nodes {spec!r}: give node names separated by ',' (e.g. feature_ingest,"
                                     "avoidance_decision)")
    unknown = [n for n in names if n not in NODE_CLASSES]
    if unknown:
        raise ContainerArgumentError(f"--nodes: unknown node {unknown[0]!r} (known: {', '.join(NODE_CLASSES)})")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ContainerArgumentError(f"--nodes: node {repeated[0]!r} given more than once")
    return names


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:  # type: ignore[override]
        raise ContainerArgumentError(message)


def parse_args(argv: Sequence[str]) -> tuple[list[str], str, list[str]]:
    """(node names, executor kind, the ROS arguments for rclpy.init) from the full ``argv`` (program first)."""
    args = list(argv)
    ros_at = args.index(ROS_ARGS) if ROS_ARGS in args else len(args)
    ap = _Parser(prog="container", add_help=False)
    ap.add_argument("--nodes", required=True)
    ap.add_argument("--executor", choices=EXECUTORS, default="single")
    ns = ap.parse_args(args[1:ros_at])
    return parse_nodes(ns.nodes), str(ns.executor), [args[0] if args else CONTAINER_NAME, *args[ros_at:]]


def node_factory(name: str) -> Callable[[], Node]:
    """The class of node ``name`` (its module imported now)."""
    module, cls = NODE_CLASSES[name]
    return getattr(importlib.import_module(module), cls)  # type: ignore[no-any-return]


class OrderedExecutor(SingleThreadedExecutor):
    """rclpy's single-threaded executor, serving ready entities node by node in the order the nodes
    were added. rclpy keeps its nodes in a set, so the order it serves them in (and whether the VPC's
    timer or the supervisor's runs first in a control period) changed from run to run with the
    nodes' addresses."""

    def __init__(self, *, context: Context | None = None) -> None:
        super().__init__(context=context)
        self._order: list[Node] = []

    def add_node(self, node: Node) -> bool:
        added = bool(super().add_node(node))
        if added:
            self._order.append(node)
        return added

    def remove_node(self, node: Node) -> None:
        super().remove_node(node)
        if node in self._order:
            self._order.remove(node)

    def get_nodes(self) -> list[Node]:
        with self._nodes_lock:
            return [n for n in self._order if n in self._nodes]


def make_executor(kind: str) -> Executor:
    if kind == "multi":
        return MultiThreadedExecutor(num_threads=2)
    return OrderedExecutor()


def raising_node(tb: types.TracebackType | None, nodes: Sequence[Node]) -> str:
    """The name of the node whose method is deepest in traceback ``tb`` ("unknown" when none is)."""
    found = "unknown"
    ids = {id(n): n for n in nodes}
    while tb is not None:
        owner = tb.tb_frame.f_locals.get("self")
        if id(owner) in ids:
            found = str(ids[id(owner)].get_name())
        tb = tb.tb_next
    return found


def apply_group_priority(nodes: Sequence[Node]) -> None:
    """Run the process at its nodes' highest ``realtime_priority`` (each node applied its own in turn, so
    the process holds the last non-zero one) and tell every node's diagnostics what it got."""
    priorities = [int(n.get_parameter(realtime.PARAM).value) for n in nodes if n.has_parameter(realtime.PARAM)]
    top = max(priorities, default=0)
    if top == 0:
        return
    result = realtime.apply_realtime_priority(top)
    for n in nodes:
        health = getattr(n, "health", None)
        if health is not None and hasattr(health, "info"):
            health.info(scheduling=result.describe())
    if not result.ok:
        nodes[0].get_logger().warning(f"scheduling: {result.describe()}")


def build_node(name: str, built: list[Node]) -> None:
    """Build node ``name`` (appended to ``built`` at once, so a later failure destroys it too) with
    run_node's checks; raises one of :data:`START_ERRORS`."""
    node = node_factory(name)()
    built.append(node)
    check_overrides(node)
    schedule_node(node)


CONTROL_PATH = ("resolution_supervisor", "vpc_controller", "mavlink_bridge")
"""The 40 Hz chain from the VPC tick to the autopilot: served first when several entities are ready."""


def control_first(nodes: Sequence[Node]) -> list[Node]:
    """``nodes`` with those of :data:`CONTROL_PATH` first (in its order), the rest as given."""
    rank = {name: i for i, name in enumerate(CONTROL_PATH)}
    return sorted(nodes, key=lambda n: rank.get(n.get_name(), len(rank)))


def wire_in_process(nodes: Sequence[Node]) -> IntraProcess | None:
    """One ``/clock`` subscription for all (:func:`.intra_process.share_clock`); deliver the topics the
    nodes exchange in-process (:mod:`.intra_process`) and log which."""
    source = intra_process.share_clock(nodes)
    if source is not None and intra_process.drive_clock(nodes, source):
        nodes[0].get_logger().info(f"{CONTAINER_NAME}: the simulator's /clock sets its members' clocks directly")
    bus = intra_process.connect(nodes)
    if bus is not None and nodes:
        nodes[0].get_logger().info(
            f"{CONTAINER_NAME}: in-process delivery (DDS still carries them out): {', '.join(sorted(bus.topics))}"
        )
    return bus


def spin(executor: Executor, nodes: Sequence[Node]) -> int:
    """Spin until shutdown; 0 on a requested stop, :data:`CALLBACK_FAILED_EXIT` when a callback raised."""
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    except Exception as exc:
        # As in run_node: an exception that the context's shutdown follows within a moment is the
        # requested stop.
        if shutdown_follows(SHUTDOWN_AFTER_SIGNAL_S, nodes[0].context if nodes else None):
            return 0
        who = raising_node(exc.__traceback__, nodes)
        text = "".join(traceback.format_exception(exc))
        print(f"[ERROR] {CONTAINER_NAME}: a callback of node {who} raised {type(exc).__name__}: {exc}; "
              f"stopping every node of this container ({', '.join(n.get_name() for n in nodes)})\n{text}",
              file=sys.stderr, flush=True)
        return CALLBACK_FAILED_EXIT
    return 0


def destroy(nodes: Sequence[Node]) -> None:
    for node in reversed(nodes):
        loop = getattr(getattr(node, "health", None), "loop", None)
        node.destroy_node()  # stops the node's own threads first (the sim's loop ticks until then)
        if loop is not None:
            loop.close()


def run_container(argv: Sequence[str] | None = None) -> int:
    """:func:`~spiral_avoid.nodes.common.run_node` for several nodes: check, init once, build each, spin
    them in one executor, stop them all (see the module doc for the exit statuses)."""
    args = list(argv if argv is not None else sys.argv)
    try:
        names, kind, ros = parse_args(args)
    except NodeConfigError as exc:
        return refuse(CONTAINER_NAME, str(exc))
    refused = init_ros(CONTAINER_NAME, ros)
    if refused is not None:
        return refused
    nodes: list[Node] = []
    bus: IntraProcess | None = None
    building = names[0]
    try:
        try:
            for building in names:
                build_node(building, nodes)
            apply_group_priority(nodes)
        except START_ERRORS as exc:
            if STOP.requested or not rclpy.utilities.ok():  # stopped while a node was being built
                return 0
            return refuse(building, str(exc))
        except (KeyboardInterrupt, ExternalShutdownException):
            return 0
        except Exception:
            if STOP.requested or not rclpy.utilities.ok():  # stopped while a node was being built
                return 0
            raise
        gc.collect()
        gc.freeze()  # see run_node: the collector then walks only what the callbacks allocate
        order = control_first(nodes)
        if kind == "single":
            bus = wire_in_process(order)
        executor = make_executor(kind)
        for node in order:  # rclpy's executors serve ready entities node by node, in this order
            executor.add_node(node)
        return spin(executor, nodes)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        STOP.cleaning_up()
        if bus is not None:
            bus.close()  # before any node goes: the threads still running publish on DDS only
        destroy(nodes)
        try_shutdown()


def main(argv: list[str] | None = None) -> int:
    """``ros2 run spiral_avoid container --nodes a,b [--executor single|multi] [--ros-args ...]``."""
    return run_container(argv)


if __name__ == "__main__":
    sys.exit(main())

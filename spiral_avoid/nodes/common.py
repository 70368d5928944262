"""What every node shares: parameter declaration from the core schema, time helpers, ``main``.

Parameters: each node declares its keys (its own and the common ``/**`` ones) with descriptors built
from :mod:`spiral_avoid.core.params` (type, range, unit, read-only). Defaults are the values of
the package's ``params/spiral_avoid.yaml``; a ``--params-file`` given with ``--ros-args`` overrides
them. Every value is validated by the same code the in-process tools use, and a bad value stops the
node with one clear line (exit status 2) instead of a traceback.
"""

from __future__ import annotations

import gc
import math
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import rclpy
import rclpy.context
import rclpy.utilities
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.utilities import try_shutdown

from spiral_avoid.core.errors import ParameterError, SpiralAvoidError
from spiral_avoid.core.local_params import RUNTIME
from spiral_avoid.core.params import COMMON, SCHEMA, ParamSpec, load_params, validate_value
from spiral_avoid.nodes import realtime
from spiral_avoid.nodes.realtime import RealtimeResult

_TYPES = {
    "float": Parameter.Type.DOUBLE,
    "int": Parameter.Type.INTEGER,
    "bool": Parameter.Type.BOOL,
    "str": Parameter.Type.STRING,
    "float_list": Parameter.Type.DOUBLE_ARRAY,
}


class NodeConfigError(SpiralAvoidError):
    """A node cannot start with the parameters it was given."""


def descriptor(name: str, spec: ParamSpec) -> ParameterDescriptor:
    """ROS parameter descriptor of a core :class:`ParamSpec`."""
    d = ParameterDescriptor(
        name=name,
        type=_TYPES[spec.kind].value,
        description=f"{spec.doc} [{spec.unit}]" if spec.unit else spec.doc,
        read_only=spec.read_only,
    )
    if spec.kind == "float" and spec.lo is not None and spec.hi is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.lo), to_value=float(spec.hi), step=0.0)]
    elif spec.kind == "int" and spec.lo is not None and spec.hi is not None:
        d.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi), step=1)]
    if spec.kind == "float_list" and spec.length is not None:
        d.additional_constraints = f"{spec.length} numbers in [{spec.lo:g}, {spec.hi:g}]"
    return d


def declare_node_params(node: Node, section: str, *, extra: Mapping[str, ParamSpec] | None = None) -> dict[str, Any]:
    """Declare ``section``'s parameters on ``node`` and return the validated values.

    Raises :class:`NodeConfigError` naming the key when a value has the wrong type or range.
    """
    defaults = load_params()[section]
    specs: dict[str, ParamSpec] = {**COMMON, **SCHEMA[section], **(extra or {})}
    values: dict[str, Any] = {}
    for key, spec in specs.items():
        default = defaults.get(key)
        if default is None:
            raise NodeConfigError(f"{node.get_name()}: no default for parameter '{key}'")
        values[key] = declare_checked(node, key, default, spec)
    node.add_on_set_parameters_callback(_reject_read_only_changes(specs))
    return values


def _reject_read_only_changes(specs: Mapping[str, ParamSpec]) -> Callable[[list[Parameter]], SetParametersResult]:
    def cb(params: list[Parameter]) -> SetParametersResult:
        for p in params:
            spec = specs.get(p.name)
            if spec is None:
                continue
            try:
                validate_value("set_parameters", p.name, p.value, spec)
            except ParameterError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    return cb


def stamp_to_s(stamp: Any) -> float:
    """builtin_interfaces/Time -> seconds."""
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def all_finite(*values: float) -> bool:
    """True when every value is a finite float."""
    return all(isinstance(v, float | int) and math.isfinite(v) for v in values)


TIMING_TRACE_PARAM = "timing_trace_dir"


def declare_checked(node: Node, key: str, default: Any, spec: ParamSpec) -> Any:
    """Declare one parameter with its descriptor and return its validated value.

    Raises :class:`NodeConfigError` naming the node and key (wrong type or range of an override).
    """
    try:
        param = node.declare_parameter(key, default, descriptor(key, spec))
    except ParameterException as exc:
        raise NodeConfigError(f"{node.get_name()}: parameter '{key}': {exc}") from exc
    try:
        return validate_value(node.get_name(), key, param.value, spec)
    except ParameterError as exc:
        raise NodeConfigError(str(exc)) from exc


def schedule_node(node: Node) -> RealtimeResult:
    """Declare the run-time parameters every node has and apply them to the process.

    ``realtime_priority`` (see :mod:`.realtime`): a refusal is logged as a warning and reported on
    ``/diagnostics`` (``scheduling``). ``timing_trace_dir``: the node's loop timing (if it times one)
    also writes its trace there. A value out of range raises :class:`NodeConfigError`.
    """
    priority = int(declare_checked(node, realtime.PARAM, 0, RUNTIME[realtime.PARAM]))
    trace_dir = str(declare_checked(node, TIMING_TRACE_PARAM, "", RUNTIME[TIMING_TRACE_PARAM]))
    health = getattr(node, "health", None)
    loop = getattr(health, "loop", None)
    if trace_dir and loop is not None:
        path = Path(trace_dir) / f"{node.get_name()}.csv"
        try:
            loop.trace_to(path)
        except OSError as exc:
            raise NodeConfigError(
                f"{node.get_name()}: parameter '{TIMING_TRACE_PARAM}': cannot write {path}: {exc.strerror or exc}"
            ) from exc
    result = realtime.apply_realtime_priority(priority)
    log = node.get_logger()
    if result.ok:
        if priority:
            log.info(f"scheduling: {result.describe()}")
    else:
        log.warning(f"scheduling: {result.describe()}")
    if health is not None and hasattr(health, "info"):
        health.info(scheduling=result.describe())
    return result


NODE_SWITCH_INTERVAL_S = 5e-4
"""Interpreter switch interval of every node process (s; CPython's default is 5 ms).

A node's second thread (the simulator's wall-clock loop, the bridge's MAVLink receiver, rclpy's
own) that wakes while the executor thread runs Python waits for the GIL up to this long, which
goes straight into the 40 Hz period's jitter.
"""


SHUTDOWN_AFTER_SIGNAL_S = 1.0
"""How long (s) an exception out of ``spin`` may precede the context's shutdown and still count as
the stop a signal asked for (rclpy shuts down from a thread of its own, after the signal)."""


def shutdown_follows(within_s: float, context: rclpy.context.Context | None = None) -> bool:
    """Whether ``context`` (default: rclpy's default context) is, or within ``within_s`` seconds becomes, shut down."""
    deadline = time.monotonic() + within_s
    while rclpy.utilities.ok(context=context):
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


def run_node(factory: Callable[[], Node], *, multithreaded: bool = False, argv: list[str] | None = None) -> int:
    """Jazzy-style ``main``: init, spin, clean shutdown on Ctrl-C or external shutdown.

    Returns 0 on a clean stop and 2 when the node refused its parameters.
    """
    if sys.getswitchinterval() > NODE_SWITCH_INTERVAL_S:
        sys.setswitchinterval(NODE_SWITCH_INTERVAL_S)
    rclpy.init(args=argv if argv is not None else sys.argv)
    node: Node | None = None
    try:
        try:
            node = factory()
            schedule_node(node)
        except (NodeConfigError, SpiralAvoidError) as exc:
            print(f"[ERROR] {exc}", file=sys.stderr)
            return 2
        except Exception:
            if not rclpy.utilities.ok():  # interrupted while the node was being built
                return 0
            raise
        # Everything built so far lives as long as the node: out of the collector's way, so that a
        # full collection in flight walks only what the callbacks allocate (tens of ms otherwise).
        gc.collect()
        gc.freeze()
        executor = MultiThreadedExecutor(num_threads=2) if multithreaded else SingleThreadedExecutor()
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            raise
        except Exception:
            # A SIGINT/SIGTERM that lands while rclpy converts a message it takes raises KeyboardInterrupt
            # inside the conversion, which pybind11 turns into a RuntimeError ("Unable to convert call
            # argument ..."); rclpy shuts the context down from its own signal thread a moment later.
            # That is the requested stop, not a crash; any other exception still is one.
            if not shutdown_follows(SHUTDOWN_AFTER_SIGNAL_S):
                raise
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            loop = getattr(getattr(node, "health", None), "loop", None)
            node.destroy_node()  # stops the node's own threads first (the sim's loop ticks until then)
            if loop is not None:
                loop.close()
        try_shutdown()
    return 0

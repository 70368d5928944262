"""What every node shares: parameter declaration from the core schema, time helpers, ``main``.

Parameters: each node declares its keys (its own and the common ``/**`` ones) with descriptors built
from :mod:`spiral_avoid.core.params` (type, range, unit, read-only). Defaults are the values of
the package's ``params/spiral_avoid.yaml``; a ``--params-file`` given with ``--ros-args`` overrides
them. Every value is validated by the same code the in-process tools use, and a bad value stops the
node with one clear line (exit status 2) instead of a traceback.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Mapping
from typing import Any

import rclpy
import rclpy.utilities
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.utilities import try_shutdown

from spiral_avoid.core.errors import ParameterError, SpiralAvoidError
from spiral_avoid.core.params import COMMON, SCHEMA, ParamSpec, load_params, validate_value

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
        try:
            param = node.declare_parameter(key, default, descriptor(key, spec))
        except ParameterException as exc:
            raise NodeConfigError(f"{node.get_name()}: parameter '{key}': {exc}") from exc
        try:
            values[key] = validate_value(node.get_name(), key, param.value, spec)
        except ParameterError as exc:
            raise NodeConfigError(str(exc)) from exc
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


def run_node(factory: Callable[[], Node], *, multithreaded: bool = False, argv: list[str] | None = None) -> int:
    """Jazzy-style ``main``: init, spin, clean shutdown on Ctrl-C or external shutdown.

    Returns 0 on a clean stop and 2 when the node refused its parameters.
    """
    rclpy.init(args=argv if argv is not None else sys.argv)
    node: Node | None = None
    try:
        try:
            node = factory()
        except (NodeConfigError, SpiralAvoidError) as exc:
            print(f"[ERROR] {exc}", file=sys.stderr)
            return 2
        except Exception:
            if not rclpy.utilities.ok():  # interrupted while the node was being built
                return 0
            raise
        executor = MultiThreadedExecutor(num_threads=2) if multithreaded else SingleThreadedExecutor()
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            raise
        except Exception:
            # A SIGINT/SIGTERM shuts the context down while the executor may be taking a message; under
            # load rclpy then raises from take_message (e.g. a pybind11 RuntimeError) instead of
            # ExternalShutdownException. Once shutdown was requested that is the requested stop, not a crash.
            if rclpy.utilities.ok():
                raise
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        try_shutdown()
    return 0

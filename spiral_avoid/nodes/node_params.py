"""Declaration and validation of node-local parameters (those not in the shared YAML)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from spiral_avoid.core.errors import ParameterError
from spiral_avoid.core.local_params import LOCAL_SCHEMA
from spiral_avoid.core.params import ParamSpec, ParamValue, validate_value
from spiral_avoid.nodes.common import (
    NodeConfigError,
    check_known_overrides,
    check_rules,
    descriptor,
    override_error,
)


def declare_local_params(
    node: Node, table: Mapping[str, ParamSpec], defaults: Mapping[str, ParamValue]
) -> dict[str, Any]:
    """Declare node-local parameters (not in the shared YAML) with descriptors and validated defaults.

    ``defaults`` maps each name to its default, ``table`` (normally the node's
    :data:`~spiral_avoid.core.local_params.LOCAL_SCHEMA` section) names to specs. Raises
    :class:`NodeConfigError` naming the key when an override has the wrong type or range, or when the
    values break a rule between parameters (:func:`~spiral_avoid.nodes.common.check_rules`); later
    sets are validated the same way.
    """
    section = next((name for name, t in LOCAL_SCHEMA.items() if t is table), None)
    if section is not None:
        check_known_overrides(node, section)
    specs = {key: table[key] for key in defaults}
    values: dict[str, Any] = {}
    for key, default in defaults.items():
        spec = specs[key]
        try:
            param = node.declare_parameter(key, default, descriptor(key, spec))
            values[key] = validate_value(node.get_name(), key, param.value, spec)
        except (ParameterException, ParameterError) as exc:
            raise NodeConfigError(f"{node.get_name()}: parameter '{key}': {override_error(key, exc)}") from exc
    check_rules(node.get_name(), values)

    def on_set(params: list[Parameter]) -> SetParametersResult:
        for p in params:
            if p.name in specs:
                try:
                    validate_value("set_parameters", p.name, p.value, specs[p.name])
                except ParameterError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)
    return values

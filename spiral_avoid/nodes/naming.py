"""ROS names of a graph under a namespace: validation, ``--ros-args`` rules, ``/diagnostics`` status names.

Topic names of the contract are relative (:mod:`spiral_avoid.nodes.topics`), so a node started with
``-r __ns:=/uav1`` publishes ``/uav1/camera/bearing``. Two names stay absolute:

- ``/clock``: rclpy's TimeSource subscribes to ``/clock``; a namespaced graph gives every node the
  remap rule ``/clock:=/uav1/clock`` (rcl applies remap rules to it like to any other topic), so two
  graphs in one domain each run on their own sim clock;
- ``/diagnostics``: the ROS convention (diagnostic_aggregator reads it), shared by every vehicle of
  the domain. A node's DiagnosticStatus is therefore named after its fully qualified name without the
  leading slash (:func:`status_name`): ``resolution_supervisor`` in the root namespace (unchanged),
  ``uav1/resolution_supervisor`` under ``/uav1``, and every consumer (the supervisor's heartbeat watch,
  the simulator's ``wait_for_nodes``, the launcher's monitor, replay and report) resolves the node
  names it looks for in its own namespace, so vehicle 2's nodes never count as vehicle 1's.
"""

from __future__ import annotations

import re
from typing import Any

_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
MAX_NAMESPACE_LENGTH = 200
"""Longest namespace accepted (rmw topic names are limited to 255 characters, contract names included)."""


def check_namespace(namespace: str) -> str:
    """A ROS namespace (``/uav1``, ``/fleet/uav_2``) normalized: ``""`` for none (``""`` or ``"/"``);
    raises ValueError with a one-line reason (the rules of rcl's ``rmw_validate_namespace``)."""
    if namespace in ("", "/"):
        return ""
    if not namespace.startswith("/"):
        raise ValueError(f"{namespace!r} must be absolute, starting with '/' (e.g. /uav1)")
    if namespace.endswith("/"):
        raise ValueError(f"{namespace!r} must not end with '/'")
    if len(namespace) > MAX_NAMESPACE_LENGTH:
        raise ValueError(f"{namespace[:20]!r}... is longer than {MAX_NAMESPACE_LENGTH} characters")
    for token in namespace[1:].split("/"):
        if not token:
            raise ValueError(f"{namespace!r} has an empty token ('//')")
        if not _TOKEN.match(token):
            raise ValueError(f"{namespace!r}: token {token!r} is not a ROS name token (letters, digits and '_', "
                             "not starting with a digit)")
    return namespace


def ros_args(namespace: str) -> list[str]:
    """The ``--ros-args`` rules that put a node into ``namespace`` with the graph's own sim clock (none for root)."""
    if not namespace or namespace == "/":
        return []
    return ["-r", f"__ns:={namespace}", "-r", f"/clock:={namespace}/clock"]


def clock_topic(namespace: str) -> str:
    """The sim clock of a graph in ``namespace``: ``/clock`` for root, ``/uav1/clock`` under ``/uav1``."""
    return f"{namespace.rstrip('/')}/clock" if namespace and namespace != "/" else "/clock"


def status_name(namespace: str, node_name: str) -> str:
    """The ``/diagnostics`` status name of ``node_name`` seen from ``namespace``: its fully qualified
    name without the leading slash. A relative name is resolved in ``namespace``
    (``("/uav1", "quadrotor_sim")`` -> ``uav1/quadrotor_sim``; root: ``quadrotor_sim``), an absolute one
    (``/uav2/quadrotor_sim``) is taken as it is."""
    if node_name.startswith("/"):
        return node_name.lstrip("/")
    ns = namespace.strip("/")
    return f"{ns}/{node_name}" if ns else node_name


def node_status_name(node: Any) -> str:
    """The status name a node publishes on ``/diagnostics`` (see :func:`status_name`)."""
    return status_name(str(node.get_namespace()), str(node.get_name()))

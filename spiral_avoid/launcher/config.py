"""What a launch starts: the graph's nodes and constants, :class:`GraphConfig`, and the per-node parameters
the launcher hands the nodes (:func:`launch_overrides`, :func:`namespaced_sections`, :func:`parse_compose`)."""

from __future__ import annotations

import os
import shlex
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from spiral_avoid.launcher.errors import LaunchArgumentError
from spiral_avoid.nodes.naming import clock_topic
from spiral_avoid.nodes.realtime import GRAPH_PRIORITIES
from spiral_avoid.sim.encounters import Encounter

NODES = (
    "quadrotor_sim",
    "mavlink_bridge",
    "feature_ingest",
    "avoidance_decision",
    "vpc_controller",
    "resolution_supervisor",
)
"""Every node of the graph; the simulator first so that it is up to hold sim time."""
SIM = "quadrotor_sim"
RECORDER = "recorder"
"""The bag recorder child (``--record``)."""
RECORDER_REPORT_PERIOD_S = 0.2
"""Wall period of the recorder's ``/diagnostics`` reports (its per-topic counts) in a launch."""
RECORDER_DRAIN_S = 5.0
"""Wall time the launcher waits, once the sim finished, for the recorder to have the sim's data."""
MONITOR = "spiral_avoid_launch_monitor"
"""Node name of the launcher's monitor (it reports on /diagnostics when the sim must wait for it)."""
SUPERVISOR = "resolution_supervisor"
BRIDGE = "mavlink_bridge"
AVOIDANCE_NODES = ("feature_ingest", "avoidance_decision", "vpc_controller")
"""The nodes whose loss the supervisor catches (its ``watched_nodes``)."""
CONTAINER_MODULE = "spiral_avoid.nodes.container"
"""What runs a ``--compose`` group of nodes in one process (:mod:`spiral_avoid.nodes.container`)."""
COMPOSE_PRESETS: dict[str, tuple[tuple[str, ...], ...]] = {
    "none": (),
    "all": (NODES,),
    "avoidance": ((*AVOIDANCE_NODES, SUPERVISOR),),
}
"""``--compose`` names: no group (one process per node), every node in one process, the four avoidance
nodes in one process (simulator and bridge separate)."""
DEFAULT_COMPOSE = "none"
"""``--compose`` default: one process per node. ``all`` measures best on CPU and on the VPC tick -> wire
latency (``python -m spiral_avoid.bench.graph --compare-compose all``, README "Measured"), but a group is
one failure domain and gives up the fail-operational isolation (a live supervisor catching a dead or hung
avoidance node), which the default keeps."""
HEARTBEAT_PERIOD_S = 0.1
"""``diagnostics_period_s`` (wall s) the launcher gives the avoidance nodes: their heartbeat."""
SUPERVISOR_HEARTBEAT_TIMEOUT_S = 0.4
"""``heartbeat_timeout_s`` the launcher gives the supervisor: a loss is seen within 0.5 s of the node's
last report (4 periods of silence; checked every 50 ms)."""
SIGNED_LINKS: tuple[tuple[str, str], ...] = ((BRIDGE, ""), (SIM, "offboard_"), (SIM, "gcs_"))
"""The graph's signable MAVLink links: (node, parameter prefix of its ``signing_*`` keys)."""


def default_domain_id() -> int:
    """1..100, claimed for this launcher's life (:mod:`spiral_avoid.domain_lock`: starting at
    ``1 + pid % 100``, skipping domains other launchers and test processes hold; 0 is never used)."""
    from spiral_avoid.domain_lock import claim_domain

    return claim_domain()


def default_signing_state_dir() -> Path:
    """Where signing timestamps persist by default: ``$XDG_STATE_HOME/spiral_avoid/signing`` (``~/.local/state``)."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "spiral_avoid" / "signing"


def signing_timestamp_file(state_dir: Path, node: str, prefix: str) -> Path:
    """The timestamp file of one link: ``<dir>/<node>.json`` or ``<dir>/<node>.<link>.json``."""
    return state_dir / (f"{node}.{prefix.rstrip('_')}.json" if prefix else f"{node}.json")


def graph_topics(namespace: str = "") -> list[str]:
    """The contract topics the graph's nodes publish (``/diagnostics`` aside), fully qualified in ``namespace``
    (the sim clock ``<ns>/clock``): what a recording must not miss."""
    from spiral_avoid.nodes import topics

    return [clock_topic(namespace) if t is topics.CLOCK else t.resolved(namespace or "/")
            for t in topics.ALL_TOPICS if t.publisher in NODES]

@dataclass
class GraphConfig:
    """What the launcher starts: the encounter, rate, duration and the plumbing around it."""

    encounter: Encounter
    rate: float = 1.0
    duration_s: float | None = None
    """Encounter time to fly; None = the encounter's own duration."""
    domain_id: int = field(default_factory=default_domain_id)
    params_file: Path | None = None
    log_dir: Path | None = None
    startup_timeout_s: float = 90.0
    gcs_port: int = 0
    """UDP port a ground station listens on (``udpin:127.0.0.1:<port>``); 0 = no GCS link."""
    overtaking: bool | None = None
    """avoidance_decision's manual overtaking override (``overtaking_override``); None = the node's own cue,
    derived from the image (the graph has no ground truth)."""
    offboard_port: int | None = None
    """UDP port the bridge listens on (and the sim sends to); None = a free one."""
    sim_overrides: dict[str, Any] = field(default_factory=dict)
    node_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    record_dir: Path | None = None
    """Record every topic into this rosbag2 bag directory (must not exist yet); None = no recording."""
    plot_path: Path | None = None
    """Draw the flight into this PNG at the end; None = no plot."""
    realtime: bool = False
    """Run the nodes under SCHED_FIFO at :data:`~spiral_avoid.nodes.realtime.GRAPH_PRIORITIES` (when permitted)."""
    stop_on_node_failure: bool = False
    """Stop everything when a node dies or hangs (False: keep the flight going to its end)."""
    signing_key: Path | None = None
    """MAVLink 2 signing key file for the simulator's links and the bridge; None = unsigned links."""
    signing_state_dir: Path | None = None
    """Directory of the links' signing timestamp files (None = :func:`default_signing_state_dir`)."""
    compose: tuple[tuple[str, ...], ...] = ()
    """Groups of nodes that each run in one process (:func:`parse_compose`); every other node runs alone."""
    compose_executor: str = "single"
    """The executor of each ``--compose`` group (:data:`spiral_avoid.nodes.container.EXECUTORS`)."""
    namespace: str = ""
    """ROS namespace of every node, the monitor and the recorder (``/uav1``; '' = none, the root): the
    graph's topics are ``/uav1/...`` and its sim clock ``/uav1/clock`` (see :mod:`spiral_avoid.nodes.naming`)."""

    @property
    def signing_dir(self) -> Path:
        return (self.signing_state_dir or default_signing_state_dir()).absolute()

    def signed_links(self) -> list[tuple[str, str]]:
        """The links the launcher signs: the bridge's, the sim's offboard link, and its GCS link when there is one."""
        if self.signing_key is None:
            return []
        return [(n, p) for n, p in SIGNED_LINKS if p != "gcs_" or self.gcs_port]

    @property
    def fly_s(self) -> float:
        return self.encounter.duration_s if self.duration_s is None else float(self.duration_s)

    @property
    def replay_command(self) -> str | None:
        """The command that replays the recorded bag (None when not recording)."""
        return None if self.record_dir is None else f"spiral-avoid-replay {shlex.quote(str(self.record_dir))}"


def launch_overrides(cfg: GraphConfig, *, offboard_port: int, waited_for: Sequence[str]) -> dict[str, Any]:
    """The launcher's per-node parameters (``{node: {"ros__parameters": {...}}}``, a ROS params file)."""
    sim: dict[str, Any] = {
        "encounter_json": cfg.encounter.to_json(),
        "duration_s": float(cfg.fly_s),
        "real_time_factor": float(cfg.rate),
        "offboard_local_port": 0,
        "offboard_remote_port": offboard_port,
        "gcs_local_port": 0,
        "gcs_remote_port": int(cfg.gcs_port),
        "wait_for_nodes": ",".join(waited_for),
        "startup_timeout_s": float(cfg.startup_timeout_s),
        "wait_for_offboard": True,
        **cfg.sim_overrides,
    }
    out: dict[str, Any] = {
        SIM: {"ros__parameters": sim},
        "mavlink_bridge": {"ros__parameters": {"listen_port": offboard_port}},
        # The supervisor's heartbeat watch (fail-operational): fast reports, short timeout.
        SUPERVISOR: {"ros__parameters": {"heartbeat_timeout_s": SUPERVISOR_HEARTBEAT_TIMEOUT_S,
                                         "watched_nodes": ",".join(AVOIDANCE_NODES)}},
        **{n: {"ros__parameters": {"diagnostics_period_s": HEARTBEAT_PERIOD_S}} for n in AVOIDANCE_NODES},
    }
    if cfg.overtaking is not None:
        out["avoidance_decision"]["ros__parameters"].update(
            {"overtaking_override": True, "overtaking": bool(cfg.overtaking)}
        )
    for node, prefix in cfg.signed_links():
        assert cfg.signing_key is not None
        out[node]["ros__parameters"].update({
            f"{prefix}signing_key_file": str(cfg.signing_key.absolute()),
            f"{prefix}signing_timestamp_file": str(signing_timestamp_file(cfg.signing_dir, node, prefix)),
        })
    if cfg.realtime:
        for node, priority in GRAPH_PRIORITIES.items():
            out.setdefault(node, {"ros__parameters": {}})["ros__parameters"]["realtime_priority"] = priority
    for node, values in cfg.node_overrides.items():
        out.setdefault(node, {"ros__parameters": {}})["ros__parameters"].update(values)
    return out


def namespaced_sections(doc: Mapping[str, Any], namespace: str) -> dict[str, Any]:
    """A ROS parameter file's sections for nodes in ``namespace``: ``feature_ingest`` -> ``/uav1/feature_ingest``
    (rcl resolves a bare section name in the root namespace only); ``/**`` and other absolute keys unchanged."""
    if not namespace:
        return dict(doc)
    return {(k if str(k).startswith("/") else f"{namespace}/{k}"): v for k, v in doc.items()}


def parse_compose(spec: str) -> tuple[tuple[str, ...], ...]:
    """``--compose``: a name of :data:`COMPOSE_PRESETS` or explicit groups ``a+b,c+d`` (each node in at most
    one group) -> the groups; raises :class:`LaunchArgumentError` in one line."""
    if spec in COMPOSE_PRESETS:
        return COMPOSE_PRESETS[spec]
    groups = tuple(tuple(n.strip() for n in g.split("+")) for g in spec.split(","))
    names = [n for g in groups for n in g]
    hint = f"a name ({', '.join(COMPOSE_PRESETS)}) or groups of nodes like feature_ingest+avoidance_decision,..."
    if not spec.strip() or any(not n for n in names):
        raise LaunchArgumentError(f"--compose {spec!r}: expected {hint}")
    unknown = [n for n in names if n not in NODES]
    if unknown:
        raise LaunchArgumentError(f"--compose: unknown node {unknown[0]!r} (nodes: {', '.join(NODES)})")
    repeated = [n for n in NODES if names.count(n) > 1]
    if repeated:
        raise LaunchArgumentError(f"--compose: node {repeated[0]!r} is in more than one place")
    return groups

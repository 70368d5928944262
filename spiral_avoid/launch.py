"""``spiral-avoid-launch``: the whole graph, six node processes over real DDS and UDP MAVLink.

``launch``/``launch_ros`` are not available from the registries here, so this is a small process
launcher of its own. It

* generates the encounter (``--encounter``, ``--seed``) with the same code and parameters as the
  campaign, and hands the simulator the exact record (``encounter_json``), so the graph flies
  precisely the encounter :class:`~spiral_avoid.campaign.encounter_run.EncounterRunner` would;
* gives the graph an environment of its own: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, a
  ``ROS_DOMAIN_ID`` (``--domain-id``, default: one no other launcher or test holds, see
  :mod:`spiral_avoid.domain_lock`) and free UDP ports for MAVLink;
* starts ``sys.executable -m spiral_avoid.nodes.<name> --ros-args --params-file <params> -p
  use_sim_time:=true --params-file <launch overrides>`` for the five avoidance/bridge nodes and the
  simulator (which owns sim time, so it runs on the wall clock), each in its own session (process
  group) with its output in ``<log dir>/<name>.log`` and ``PR_SET_PDEATHSIG`` so that even a
  SIGKILLed launcher leaves no node behind;
* watches the graph from a monitor node in its own process (``spiral_avoid_launch_monitor``) and
  prints a live status line (phase, encounter time, supervisor mode, range, J_psi*) on stderr;
* when the simulator reports ``finished`` (or Ctrl-C / SIGTERM arrives, or a node fails and the flight
  cannot or must not go on, see below) stops every child: SIGCONT (a stopped node could not stop
  otherwise), SIGINT to its process group, up to 10 s, then SIGTERM, then SIGKILL;
* prints the outcome: minimum range, the decision (branch and explanation from
  ``/avoidance/decision``), ``k_d`` and ``k_s``, collision or not. With ``--json`` the last line of
  stdout is one JSON object (see :func:`outcome_record`).

Node failures (fail-operational, issue 11). A node *died* when its process exited (the report gives the
exit status or the signal); it *hung* when its process is stopped (``/proc/<pid>/stat`` state ``T`` or
``t``: SIGSTOP, a debugger) or, alive, sent no ``/diagnostics`` for :data:`HANG_TIMEOUT_S` of wall time
while the encounter runs (every node reports at least once a second). Each failure is printed on stderr
at once (node, how, wall and encounter time) and recorded in the outcome (``node_failures``). By default the
flight goes on to its end: the graph degrades as designed. The avoidance nodes' loss is caught by
``resolution_supervisor``, which watches their ``/diagnostics`` heartbeat (the launcher makes them
report every :data:`HEARTBEAT_PERIOD_S` and gives the supervisor ``heartbeat_timeout_s`` =
:data:`SUPERVISOR_HEARTBEAT_TIMEOUT_S`, so a loss is detected within 0.5 s) and its outputs' age, and
flies regular control; a dead supervisor or bridge leaves the autopilot without fresh setpoints, and
it fails safe (PX4's offboard-loss failsafe, HOLD). Each failure's ``took_over`` says which of these
happened and when (from the supervisor's and the simulator's own reports), ``altitude_loss_m`` how much
height the vehicle lost after it. The launch stops at once instead, as it always did, with
``--stop-on-node-failure``, when the simulator fails (it is the flight), and when a node fails before the
encounter started (there is no flight to keep going yet).

Arguments and parameters are checked before anything starts, with the rules the nodes apply
(:func:`check_args`, :func:`check_graph_config`): every value the launcher hands a node (``--seed``,
``--rate``, ``--duration``, ``--gcs-port``, ...) against that node's parameter spec, the parameter
file as each node will read it (readable, UTF-8, YAML, known keys, ranges, and the ROS types:
``horizon: 10.0`` is a DOUBLE, which an INTEGER parameter refuses) and the nodes' cross-checks (the
core's own config constructors: thrust bounds, sigma bounds, ...). A bad one is reported in one line
on stderr, exit status 2, and no process is started.

Recording (``--record DIR``): a seventh child, ``python -m spiral_avoid.bags.recorder --out DIR
--all --use-sim-time``, started before the nodes with the graph's environment. The simulator
counts it among ``wait_for_nodes``, so sim time (and with it every message of the run, pre-roll
included) starts only once the recorder is subscribed and reporting on ``/diagnostics``. When the
simulator finishes, the launcher waits (up to 5 s) until the recorder's per-topic counts show every
message the simulator published (``recording_complete`` in the outcome), since a writer's samples
not yet acknowledged die with its process; then it stops the nodes. The recorder is
stopped last, with SIGINT, after every node has stopped, so the bag is closed properly (summary,
footer, ``metadata.yaml``) and holds the nodes' final messages. Its exit status is in
``nodes_exit_codes`` as ``recorder``; the outcome names the bag and the command that replays it
(``spiral-avoid-replay DIR``).

Flight plot (``--plot FILE.png``): the monitor also collects ``/sim/own/pose`` and
``/sim/intruder/pose`` (stamped, one pair per control instant) and ``/supervisor/state`` (the
supervisor's mode and J_psi* of each step, stamped t_k), so every value lands on its own instant
whenever it arrives. The simulator waits for the monitor too (it reports on ``/diagnostics`` once
these topics have a matched publisher), so no instant of the encounter is missed. At the end it builds a
:class:`~spiral_avoid.sim.closed_loop.FlightLog` (:func:`build_flight_log`) and draws it with
:func:`~spiral_avoid.campaign.plots.plot_flight`.

Start-up sequencing: node start-up is slow (each Python is re-executed once by the ROS wheels'
bootstrapper, then imports CasADi and builds the VPC), so the simulator holds sim time at 0 until
every other node has reported on ``/diagnostics`` (``wait_for_nodes``: the node is constructed and
spinning), then runs a pre-roll with the vehicle parked in its trimmed initial state while the
bridge arms it and engages OFFBOARD over MAVLink (PX4's rule: > 2 Hz of setpoints for 1 s of sim
time), and starts the encounter clock 0.5 s of sim time after OFFBOARD engaged. Encounter time =
sim time - ``encounter_start_s``; all times this launcher reports (``k_d_s``, ``k_s_s``,
``t_min_range_s``) are encounter times, so they compare directly with the in-process run; the raw
sim-time stamps are reported too.

MAVLink 2 signing (``--signing-key FILE``: 32 raw bytes or 64 hex digits, e.g. ``openssl rand -hex 32 >
FILE; chmod 600 FILE``): the simulator's offboard link (and its GCS link with ``--gcs-port``) and the
bridge sign every frame with that key and take only correctly signed, fresh frames. Each of them keeps its
signing timestamps in a file of its own under ``--signing-state-dir`` (default
``$XDG_STATE_HOME/spiral_avoid/signing``, i.e. ``~/.local/state/spiral_avoid/signing``, created with mode
700): ``mavlink_bridge.json``, ``quadrotor_sim.offboard.json``, ``quadrotor_sim.gcs.json``. They survive
the launch, so frames captured in one run are refused as replays in the next. The key and the state
directory are checked before anything starts (a bad key: one line, exit status 2), and so is that no
other launch is using the same state files. A ground station on ``--gcs-port`` must sign with the same key
(pymavlink: ``mav.setup_signing(key, sign_outgoing=True)``); the outcome's ``signing`` gives each signed
link's counters.

Namespace (``--namespace /uav1``, checked like every argument: absolute, valid ROS name tokens): every
node, the recorder and the monitor run under it (``-r __ns:=/uav1``; topics ``/uav1/camera/bearing``,
...) on the graph's own sim clock (``-r /clock:=/uav1/clock``, which rclpy's TimeSource honours), the
parameter file and the launcher's overrides are handed over with their node sections fully qualified
(``/uav1/feature_ingest:``; rcl matches a bare ``feature_ingest:`` to ``/feature_ingest`` only), and
``/diagnostics``, shared by every vehicle of the domain, is matched by fully qualified status names
(:mod:`spiral_avoid.nodes.naming`). Two launchers in one ``--domain-id`` with different namespaces fly
without cross-talk (each picks its own free UDP ports); the outcome's ``namespace`` and
``encounter_received`` (what its own simulator published) show it. Without ``--namespace`` the names
on the wire are the root-namespace ones, as before.

Composition (``--compose SPEC``: ``none``, ``all``, ``avoidance`` or groups ``a+b,c+d``, checked like every
argument): each group runs in one process, :mod:`spiral_avoid.nodes.container` (one context, one executor,
still over topics), with the same ROS arguments a node of it would get alone (rcl applies the parameter
files by node name). Every node of a group is the same child: when the container dies or hangs, each of
its nodes is reported died or hung, each gets its exit status in ``nodes_exit_codes``, and its log is
``<log dir>/a+b.log``. With ``--realtime`` a group runs at its highest member's priority (one process, one
policy: the container applies the largest ``realtime_priority`` of its nodes).

Exit status: 0 when the encounter finished and every node exited cleanly (status 0) when asked,
1 when a node died or hung (whether the flight went on, status ``degraded``, or not, ``node_died`` /
``node_hung``) or did not stop cleanly, 2 for bad arguments or parameters (nothing started), 3 on a
start-up timeout, 4 on an overall timeout, 130 / 143 when interrupted by SIGINT / SIGTERM.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import ctypes
import dataclasses
import fcntl
import functools
import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml

from spiral_avoid.core.errors import ParameterError, SpiralAvoidError
from spiral_avoid.core.local_params import (
    LOCAL_SCHEMA,
    REGULAR_VPC_KEYS,
    SIGNING_LINK_IDS,
    SUPERVISOR_VPC_KEYS,
    file_local_specs,
    local_spec,
)
from spiral_avoid.core.outcome import classify, is_collision
from spiral_avoid.core.params import (
    SCHEMA,
    WILDCARD,
    check_ros_type,
    cross_check,
    load_params,
    params_dir,
    spec_for,
    validate_value,
)
from spiral_avoid.mavlink.signing import config_from_params, load_secret_key
from spiral_avoid.nodes.naming import check_namespace, clock_topic, ros_args, status_name
from spiral_avoid.nodes.realtime import GRAPH_PRIORITIES
from spiral_avoid.sim.closed_loop import FlightLog
from spiral_avoid.sim.encounters import KINDS, Encounter, EncounterConfig, generate_encounter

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
"""Table I: a minimum range below this is a collision (the campaign's rule)."""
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
"""``--compose`` default. ``python -m spiral_avoid.bench.graph --compare-compose`` (README, "Composition"):
composing saved 13-14 % of the graph's CPU but no composition was better on the jitter and latency tails,
and a group is one failure domain (it gives up the fail-operational isolation), so one process per node."""
HEARTBEAT_PERIOD_S = 0.1
"""``diagnostics_period_s`` (wall s) the launcher gives the avoidance nodes: their heartbeat."""
SUPERVISOR_HEARTBEAT_TIMEOUT_S = 0.4
"""``heartbeat_timeout_s`` the launcher gives the supervisor: a loss is seen within 0.5 s of the node's
last report (4 periods of silence; checked every 50 ms)."""
HANG_TIMEOUT_S = 3.0
"""Wall s without a ``/diagnostics`` report after which the launcher reports a live node as hung (every
node reports at least once a second; a stopped process is reported at once)."""
SIGNED_LINKS: tuple[tuple[str, str], ...] = ((BRIDGE, ""), (SIM, "offboard_"), (SIM, "gcs_"))
"""The graph's signable MAVLink links: (node, parameter prefix of its ``signing_*`` keys)."""
SIGNING_COUNTER_KEYS = ("signed", "unsigned_rejected", "bad_signature", "replayed", "too_old")
_PR_SET_PDEATHSIG = 1


# --- small helpers -------------------------------------------------------------------------------


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that is free right now (the kernel's choice for port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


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


def graph_env(domain_id: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of the graph's processes: localhost discovery, own domain, this package importable."""
    env = dict(os.environ if base is None else base)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; conflicts with the discovery range
    env["ROS_DOMAIN_ID"] = str(domain_id)
    pkg_root = str(Path(__file__).resolve().parents[1])
    parts = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    if pkg_root not in parts:
        env["PYTHONPATH"] = os.pathsep.join([pkg_root, *parts])
    env.setdefault("PYTHONUNBUFFERED", "1")
    env.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
    return env


try:
    _LIBC: Any = ctypes.CDLL(None)
except OSError:  # pragma: no cover - not Linux/glibc
    _LIBC = None


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """preexec_fn: SIGTERM this child when the launcher dies (Linux ``PR_SET_PDEATHSIG``); nothing else."""
    if _LIBC is not None:
        _LIBC.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)


def graph_topics(namespace: str = "") -> list[str]:
    """The contract topics the graph's nodes publish (``/diagnostics`` aside), fully qualified in ``namespace``
    (the sim clock ``<ns>/clock``): what a recording must not miss."""
    from spiral_avoid.nodes import topics

    return [clock_topic(namespace) if t is topics.CLOCK else t.resolved(namespace or "/")
            for t in topics.ALL_TOPICS if t.publisher in NODES]


# --- the graph's processes -----------------------------------------------------------------------


@dataclass
class Child:
    """One node process."""

    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    log_file: IO[bytes]
    exit_code: int | None = None

    @property
    def pid(self) -> int:
        return int(self.popen.pid)

    def poll(self) -> int | None:
        if self.exit_code is None:
            self.exit_code = self.popen.poll()
        return self.exit_code

    def tail(self, n: int = 15) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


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


class Graph:
    """The six node processes of one run (and the recorder, when recording): start, watch, stop (no orphans)."""

    def __init__(self, cfg: GraphConfig) -> None:
        self.cfg = cfg
        self.params_file = cfg.params_file or params_dir() / "spiral_avoid.yaml"
        self.params = load_params([self.params_file], local=file_local_specs())
        """The parameters the nodes run with (the user's ``--params-file``, else the package's), loaded
        once: the outcome's k_s and the plot use its T_s, never the package default."""
        self.log_dir = cfg.log_dir or Path(tempfile.mkdtemp(prefix="spiral_avoid_launch_"))
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = graph_env(cfg.domain_id)
        self.offboard_port = cfg.offboard_port or free_udp_port()
        self.children: dict[str, Child] = {}
        self.overrides_file = self.log_dir / "launch_overrides.yaml"
        self.recording_behind: list[str] | None = None
        """Sim topics the recorder had not written every message of when the graph was stopped (None:
        not checked, because not recording or the run did not finish)."""

    @property
    def names(self) -> tuple[str, ...]:
        """Every child, in start order: the recorder (when recording) first, then the nodes."""
        return ((RECORDER,) if self.cfg.record_dir is not None else ()) + NODES

    def processes(self) -> list[tuple[str, tuple[str, ...]]]:
        """Every child process in start order: (label, the nodes it runs). A ``--compose`` group starts
        where its first node would have (labelled ``a+b``), every other child alone."""
        group_of = {n: g for g in self.cfg.compose for n in g}
        out: list[tuple[str, tuple[str, ...]]] = []
        seen: set[str] = set()
        for name in self.names:
            if name not in seen:
                group = group_of.get(name, (name,))
                seen.update(group)
                out.append(("+".join(group), group))
        return out

    def waited_for(self) -> list[str]:
        """What the simulator waits for before sim time starts: every other child (and the monitor when plotting)."""
        names = [n for n in self.names if n != SIM]
        return [*names, MONITOR] if self.cfg.plot_path is not None else names

    def overrides(self) -> dict[str, Any]:
        """The launcher's per-node parameters (written as a ROS params file, node sections fully
        qualified under a namespace: rcl matches a bare ``feature_ingest:`` section to ``/feature_ingest`` only)."""
        out = launch_overrides(self.cfg, offboard_port=self.offboard_port, waited_for=self.waited_for())
        return namespaced_sections(out, self.cfg.namespace)

    def command(self, name: str) -> list[str]:
        """The command line of child ``name``: a node, the recorder, or a ``--compose`` group ``a+b``."""
        if "+" in name:
            return self.container_command(tuple(name.split("+")))
        if name == RECORDER:
            assert self.cfg.record_dir is not None
            return [sys.executable, "-m", "spiral_avoid.bags.recorder", "--out", str(self.cfg.record_dir), "--all",
                    "--use-sim-time", "--wait-for-publishers", ",".join(graph_topics(self.cfg.namespace)),
                    "--report-period", str(RECORDER_REPORT_PERIOD_S),
                    *(["--ros-args", *ros_args(self.cfg.namespace)] if self.cfg.namespace else [])]
        cmd = [sys.executable, "-m", f"spiral_avoid.nodes.{name}", "--ros-args", *ros_args(self.cfg.namespace),
               "--params-file", str(self.node_params_file)]
        if name != SIM:
            cmd += ["-p", "use_sim_time:=true"]
        return [*cmd, "--params-file", str(self.overrides_file)]

    def container_command(self, group: tuple[str, ...]) -> list[str]:
        """One process for ``group``: the same ROS arguments as each node's own, since rcl applies the
        parameter files' sections by node name. Sim time: every node but the simulator; with the simulator in
        the group, as per-node sections of a file of its own (:meth:`sim_time_file`), ``-p`` rules cannot
        name a node in a namespace."""
        cmd = [sys.executable, "-m", CONTAINER_MODULE, "--nodes", ",".join(group),
               "--executor", self.cfg.compose_executor, "--ros-args",
               *ros_args(self.cfg.namespace), "--params-file", str(self.node_params_file)]
        if SIM not in group:
            cmd += ["-p", "use_sim_time:=true"]
        else:
            cmd += ["--params-file", str(self.sim_time_file(group))]
        return [*cmd, "--params-file", str(self.overrides_file)]

    def sim_time_file(self, group: tuple[str, ...]) -> Path:
        """The ``use_sim_time: true`` sections of a group holding the simulator (written by :meth:`start`)."""
        return self.log_dir / f"sim_time.{'+'.join(group)}.yaml"

    @property
    def node_params_file(self) -> Path:
        """The parameter file the nodes get: the given one, or under a namespace its copy with the node
        sections fully qualified (written by :meth:`start`)."""
        return self.log_dir / "params_namespaced.yaml" if self.cfg.namespace else self.params_file

    def start(self) -> None:
        """Write the overrides and start every child (before any rclpy thread exists in this process)."""
        if self.cfg.signing_key is not None:
            self.cfg.signing_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        self.overrides_file.write_text(yaml.safe_dump(self.overrides(), width=1_000_000, sort_keys=True))
        if self.cfg.namespace:
            doc = yaml.safe_load(self.params_file.read_text(encoding="utf-8")) or {}
            self.node_params_file.write_text(yaml.safe_dump(namespaced_sections(doc, self.cfg.namespace),
                                                            width=1_000_000, sort_keys=False))
        for label, group in self.processes():
            if len(group) > 1 and SIM in group:
                doc = {n: {"ros__parameters": {"use_sim_time": True}} for n in group if n != SIM}
                self.sim_time_file(group).write_text(yaml.safe_dump(namespaced_sections(doc, self.cfg.namespace)))
            log_path = self.log_dir / f"{label}.log"
            log_file = log_path.open("wb")
            popen = subprocess.Popen(
                self.command(label),
                stdin=subprocess.DEVNULL,
                stdout=log_file,
                stderr=subprocess.STDOUT,
                env=self.env,
                start_new_session=True,
                preexec_fn=_die_with_parent,
            )
            child = Child(label, popen, log_path, log_file)
            for name in group:  # a composed group: each of its nodes is this child (its failures, exit status)
                self.children[name] = child

    def dead(self) -> list[Child]:
        """Children that have exited."""
        return [c for c in self.children.values() if c.poll() is not None]

    def pids(self) -> dict[str, int]:
        """Per node (and recorder) its process id; the nodes of a ``--compose`` group share one."""
        return {n: c.pid for n, c in self.children.items()}

    def process_pids(self) -> dict[str, int]:
        """Per child process (a ``--compose`` group labelled ``a+b``) its process id, each process once."""
        return {c.name: c.pid for c in self._unique(self.children.values())}

    @staticmethod
    def _unique(children: Iterable[Child]) -> list[Child]:
        """Each child process once (the nodes of a ``--compose`` group share theirs), in order."""
        return list({id(c): c for c in children}.values())

    def stop(self, *, grace_s: float = 10.0, term_s: float = 3.0) -> dict[str, int | None]:
        """Stop the nodes, then the recorder (so it records to the end); returns every child's exit code.

        Each group: SIGINT to every live child's process group, wait up to ``grace_s``, then SIGTERM,
        then SIGKILL.
        """
        for c in self._unique(self.children.values()):  # a stopped (SIGSTOP) child acts on no other signal
            if c.poll() is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(c.pid, signal.SIGCONT)
        nodes = self._unique(c for n, c in self.children.items() if n != RECORDER)
        self._stop(nodes, grace_s=grace_s, term_s=term_s)
        self._stop([c for n, c in self.children.items() if n == RECORDER], grace_s=grace_s, term_s=term_s)
        for c in self._unique(self.children.values()):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(c.pid, signal.SIGKILL)  # anything left in the child's group (it had none)
            c.log_file.close()
        return {n: c.exit_code for n, c in self.children.items()}

    @staticmethod
    def _stop(children: Sequence[Child], *, grace_s: float, term_s: float) -> None:
        for sig, wait_s in ((signal.SIGINT, grace_s), (signal.SIGTERM, term_s), (signal.SIGKILL, 5.0)):
            live = [c for c in children if c.poll() is None]
            if not live:
                break
            for c in live:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(c.pid, sig)
            deadline = time.monotonic() + wait_s
            for c in live:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    c.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
                c.poll()

    def recorder_summary(self) -> str | None:
        """The recorder's last line (``recorded N messages on M topics to DIR``), if it printed one."""
        c = self.children.get(RECORDER)
        if c is None:
            return None
        lines = [ln for ln in c.tail(40).splitlines() if ln.startswith("recorded ")]
        return lines[-1] if lines else None


# --- node failures -----------------------------------------------------------------------------


def process_state(pid: int) -> str | None:
    """The state letter of ``pid`` in ``/proc/<pid>/stat`` (``R``, ``S``, ``T`` stopped, ``Z``, ...); None if gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def signal_name(exit_code: int | None) -> str | None:
    """The signal that ended a child (``SIGKILL`` for exit code -9), None when it exited by itself."""
    if exit_code is None or exit_code >= 0:
        return None
    try:
        return signal.Signals(-exit_code).name
    except ValueError:
        return f"signal {-exit_code}"


@dataclass
class NodeFailure:
    """A child that died or hung during the run. Times: ``wall_s`` since the launch started, ``sim_time_s``
    the graph's clock and ``encounter_time_s`` (None before the encounter started) when the launcher saw it."""

    node: str
    kind: str
    """``died`` (the process exited) or ``hung`` (stopped, or silent on /diagnostics while alive)."""
    how: str
    wall_s: float
    sim_time_s: float | None
    encounter_time_s: float | None
    exit_code: int | None = None
    signal: str | None = None
    recovered_wall_s: float | None = None
    """A hung node that reported again (e.g. after SIGCONT): when the launcher saw it."""
    took_over: str = ""
    """What kept the vehicle flying (filled in at the end, from the nodes' own reports)."""
    detected_s: float | None = None
    """Encounter time at which the supervisor lost the node's heartbeat (avoidance nodes; None if it did not)."""
    regular_since_s: float | None = None
    """Encounter time of the supervisor's first regular-control setpoint in 'avoiding' mode that the failure
    caused (None: it flew regular control anyway, or none)."""
    last_output_s: float | None = None
    """vpc_controller: encounter time (stamp) of its last output the supervisor received."""
    altitude_loss_m: float | None = None
    """Most height lost after the failure, m (from ``/sim/own/pose``; None without poses after it)."""

    def line(self) -> str:
        when = f"t={self.encounter_time_s:.3f} s" if self.encounter_time_s is not None else "before the encounter"
        return f"node {self.node} {self.kind} ({self.how}) at {when} (wall {self.wall_s:.1f} s)"


class FailureWatch:
    """Finds children that died or hung, each reported once (a hung node again only after it recovered)."""

    def __init__(self, graph: Graph, t0: float, *, hang_timeout_s: float = HANG_TIMEOUT_S) -> None:
        self.graph = graph
        self.t0 = t0
        self.hang_timeout_s = hang_timeout_s
        self.failures: list[NodeFailure] = []
        self._open: dict[str, NodeFailure] = {}
        """Per child, its failure still in force (a died one forever)."""

    def check(self, mon: Monitor, now: float) -> list[NodeFailure]:
        """New failures since the last call (``now``: monotonic s). Silence counts only while the encounter
        runs (start-up has its own timeout, and a node may be busy building before it)."""
        running = mon.sim().get("phase") == "running"
        new: list[NodeFailure] = []
        for name, child in self.graph.children.items():
            code = child.poll()
            current = self._open.get(name)
            if code is not None:
                if current is None or current.kind != "died":
                    sig = signal_name(code)
                    how = f"killed by {sig}" if sig else f"exit status {code}"
                    new.append(self._fail(mon, now, name, "died", how, exit_code=code, signal=sig))
                continue
            state = process_state(child.pid)
            silent = self._silent_for(mon, name, now) if running else None
            hung = state in ("T", "t") or silent is not None
            silence_unknown = not running and current is not None and current.how.startswith("alive")
            if current is not None and not hung and not silence_unknown:
                current.recovered_wall_s = round(now - self.t0, 3)
                del self._open[name]
            elif current is None and hung:
                how = (f"process stopped (state {state})" if state in ("T", "t")
                       else f"alive but no /diagnostics for {silent:.1f} s")
                new.append(self._fail(mon, now, name, "hung", how))
        return new

    def _silent_for(self, mon: Monitor, name: str, now: float) -> float | None:
        last = mon.diag_wall.get(name)
        if last is None or now - last <= self.hang_timeout_s:
            return None
        return now - last

    def _fail(self, mon: Monitor, now: float, name: str, kind: str, how: str, **extra: Any) -> NodeFailure:
        sim_t = mon.sim_time_s()
        start = _float(mon.sim(), "encounter_start_s")
        f = NodeFailure(name, kind, how, round(now - self.t0, 3), round(sim_t, 3),
                        None if start is None else round(sim_t - start, 3), **extra)
        self.failures.append(f)
        self._open[name] = f
        return f


def resolve_takeover(f: NodeFailure, mon: Monitor, failed: set[str]) -> None:
    """Fill in what kept the vehicle flying after failure ``f`` (``took_over``, ``detected_s``,
    ``regular_since_s``, ``last_output_s``), from the supervisor's and the simulator's final reports;
    ``failed`` names every child that failed during the run."""
    sim = mon.sim()
    start = _float(sim, "encounter_start_s")
    sup = mon.diagnostics.get(SUPERVISOR, {})

    def rel(key: str) -> float | None:
        t = _float(sup, key)
        return None if t is None or start is None else round(t - start, 3)

    if f.node in AVOIDANCE_NODES and SUPERVISOR not in failed:
        f.detected_s = rel(f"lost_{f.node}_at_s")
        if f.node == "vpc_controller":
            f.last_output_s = rel("last_vpc_output_s")
        since, until = rel("regular_fallback_since_s"), rel("regular_fallback_until_s")
        if since is not None and not (until is not None and f.encounter_time_s is not None
                                      and until < f.encounter_time_s):
            f.regular_since_s = since
    f.took_over = took_over(f, mon, failed)


def took_over(f: NodeFailure, mon: Monitor, failed: set[str]) -> str:
    """What kept the vehicle flying after failure ``f`` (one sentence; encounter times), given
    :func:`resolve_takeover`'s times and the supervisor's and the simulator's final reports."""
    sim = mon.sim()

    def enc(t: float | None) -> str:
        return "?" if t is None else f"{t:.3f} s"

    autopilot = f"autopilot mode {sim.get('mode', '?')}, failsafe {sim.get('failsafe', '?')} at the end"
    if f.node == SIM:
        return "nothing: the simulator is the flight; the launch stopped"
    if f.node == RECORDER:
        return "nothing needed: the flight went on, the bag ends there"
    if f.node in (SUPERVISOR, BRIDGE):
        return (f"the autopilot's offboard-loss failsafe: no fresh setpoint reaches it ({autopilot})")
    if SUPERVISOR in failed:
        return f"no supervisor (it failed too): the autopilot's offboard-loss failsafe ({autopilot})"
    sup = mon.diagnostics.get(SUPERVISOR, {})
    detected = f"; the supervisor lost its heartbeat at t={enc(f.detected_s)}" if f.detected_s is not None else ""
    if f.regular_since_s is not None:
        until = _float(sup, "regular_fallback_until_s")
        reason = sup.get("regular_fallback_reason", "")
        last = " to the end" if until is None else " until the node came back"
        return f"regular control by {SUPERVISOR} from t={enc(f.regular_since_s)}{last} ({reason}){detected}"
    mode = mon.mode or sup.get("mode", "?")
    if mode != "avoiding":
        return f"regular control by {SUPERVISOR} (in '{mode}' mode: it was flying it already){detected}"
    return f"none reported: {SUPERVISOR} stayed in '{mode}' mode on the VPC's command{detected}"


def altitude_loss(down: Sequence[tuple[float, float]], t: float | None) -> float | None:
    """Most height lost after sim time ``t`` (m, >= 0): ``down`` = (stamp s, NED down m) samples, the height
    at ``t`` taken from the last sample at or before it. None without samples around ``t``."""
    if t is None:
        return None
    before = [z for s, z in down if s <= t]
    after = [z for s, z in down if s >= t]
    if not before or not after:
        return None
    return round(max(0.0, max(after) - before[-1]), 4)


# --- the flight plot ---------------------------------------------------------------------------


@dataclass
class FlightSeries:
    """What the monitor collects for the flight plot (``--plot``), every entry on its own instant.

    ``own`` / ``intruder``: header stamp (sim time, ns) -> NED position (m), of ``/sim/*/pose``.
    ``states``: step k -> (mode, J_psi* or NaN) of ``/supervisor/state``, which the supervisor
    publishes stamped t_k at each step. Nothing depends on when a message reached the monitor.
    """

    own: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    intruder: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    states: dict[int, tuple[str, float]] = field(default_factory=dict)


def build_flight_log(
    series: FlightSeries,
    *,
    encounter_start_s: float,
    dt: float,
    duration_s: float | None = None,
    k_d_stamp_s: float | None = None,
    k_s_stamp_s: float | None = None,
    min_range_m: float | None = None,
    t_min_range_s: float | None = None,
) -> FlightLog:
    """A :class:`~spiral_avoid.sim.closed_loop.FlightLog` (encounter time) from the graph's series.

    One sample per control instant of the encounter at which both poses arrived (stamps from
    ``encounter_start_s`` to ``encounter_start_s + duration_s``): ``t`` = stamp - encounter start,
    ``own``, ``intruder``, ``range_m`` = |intruder - own| (bit-identical to what the sim publishes on
    ``/sim/range`` for that instant). ``j_psi`` and ``mode``: the supervisor's state of the sample's step
    (:attr:`FlightSeries.states`; for a step whose state did not arrive, J_psi* NaN and the mode of the
    latest earlier step that did, ``regular`` before any). ``k_d`` / ``k_s``: indices of the samples at
    those stamps. ``min_range_m`` / ``t_min_range_s`` (encounter time): the sim's segment-exact values
    when given, else the sampled minimum.
    """
    from spiral_avoid.core.supervisor import Mode

    dt_ns = round(dt * 1e9)
    start_ns = round(encounter_start_s * 1e9)
    end_ns = math.inf if duration_s is None else start_ns + round(duration_s * 1e9)
    stamps = sorted(s for s in series.own if s in series.intruder and start_ns <= s <= end_ns)
    log = FlightLog(dt=dt)
    known = sorted(series.states)
    for s in stamps:
        k = round(s / dt_ns)
        own = np.asarray(series.own[s], dtype=float)
        intr = np.asarray(series.intruder[s], dtype=float)
        log.t.append(round((s - start_ns) * 1e-9, 9))
        log.own.append(own)
        log.intruder.append(intr)
        log.range_m.append(float(np.linalg.norm(intr - own)))
        state = series.states.get(k)
        log.j_psi.append(state[1] if state is not None else math.nan)
        i = bisect.bisect_right(known, k) - 1
        log.mode.append(Mode(series.states[known[i]][0]) if i >= 0 else Mode.REGULAR)
    ks = [round(s / dt_ns) for s in stamps]

    def index(stamp_s: float | None) -> int | None:
        if stamp_s is None:
            return None
        k = round(stamp_s / dt)
        return ks.index(k) if k in ks else None

    log.k_d, log.k_s = index(k_d_stamp_s), index(k_s_stamp_s)
    finite = [v for v in log.j_psi if math.isfinite(v)]
    log.min_j_psi = min(finite) if finite else math.inf
    if min_range_m is not None and t_min_range_s is not None:
        log.min_range_m, log.t_min_range_s = float(min_range_m), float(t_min_range_s)
    elif log.range_m:
        i = int(np.argmin(log.range_m))
        log.min_range_m, log.t_min_range_s = log.range_m[i], log.t[i]
    return log


# --- the monitor -------------------------------------------------------------------------------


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
        """Wait up to ``timeout_s`` for a message, then handle whatever else is queued (bounded)."""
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


def _float(values: Mapping[str, str], key: str) -> float | None:
    try:
        v = float(values[key])
    except (KeyError, ValueError):
        return None
    return v if math.isfinite(v) else None


def status_line(mon: Monitor, fly_s: float) -> str:
    sim = mon.sim()
    phase = sim.get("phase", "starting")
    start = _float(sim, "encounter_start_s")
    t_enc = mon.sim_time_s() - start if start is not None else 0.0
    rng = f"{mon.range_m:6.2f} m" if math.isfinite(mon.range_m) else "   -   "
    jp = f"{mon.j_psi:7.3f}" if math.isfinite(mon.j_psi) else "   -   "
    return (
        f"[{phase:>17}] t={t_enc:6.2f}/{fly_s:.1f} s  autopilot={sim.get('mode', '-'):8} "
        f"supervisor={mon.mode or '-':9} range={rng}  J_psi*={jp}"
    )


def k_s_stamp_of(mon: Monitor, period: float) -> float | None:
    """Sim time of k_s: the supervisor's reported ``k_s`` (exact), else when ``resolved`` arrived."""
    sup = mon.diagnostics.get("resolution_supervisor", {})
    if sup.get("k_s", "").strip().lstrip("-").isdigit():
        return int(sup["k_s"]) * period
    return mon.mode_sim_t.get("resolved")


LOOP_KEYS = ("loop_jitter_p50_ms", "loop_jitter_p99_ms", "loop_jitter_max_ms", "loop_intervals", "loop_ticks_missed")
"""The loop-timing values of a node's /diagnostics copied into the outcome record."""


def outcome_record(
    mon: Monitor,
    graph: Graph,
    *,
    status: str,
    exit_codes: Mapping[str, int | None],
    wall_s: float,
    plot: Mapping[str, Any] | None = None,
    failures: Sequence[NodeFailure] = (),
) -> dict[str, Any]:
    """The run's outcome. Times are encounter times (s since the encounter start); ``*_stamp_s`` raw sim time.

    Keys: ``status``, ``outcome`` (collision | successful | unsuccessful, the campaign's rule),
    ``min_range_m``, ``t_min_range_s``, ``collision``, ``k_d_s``, ``k_s_s`` (null when it did not
    happen), ``decision`` (branch, explanation, rules, ... from /avoidance/decision; null if none),
    ``min_j_psi``, ``nodes_exit_codes`` (the recorder's too when recording), ``nodes_scheduling``
    (each node's ``scheduling`` report, e.g. its SCHED_FIFO priority), ``loop_timing`` (the 40 Hz
    loops' own jitter reports, :data:`LOOP_KEYS`, over each node's life), ``encounter`` (the
    record; ``encounter_received``: the one the simulator published, as the monitor received it),
    ``bag`` and ``replay_command`` (null unless recording; ``recorder_summary``: the
    recorder's last line; ``recording_complete``: the recorder had written every message the sim
    published before the graph was stopped, null unless recording a run that finished), ``plot``
    (``path``, ``samples``, ``k_d``, ``k_s`` indices; null unless plotting), ``node_failures`` (one
    :class:`NodeFailure` each: ``node``, ``kind`` died | hung, ``how``, ``wall_s``, ``sim_time_s``,
    ``encounter_time_s``, ``exit_code``, ``signal``, ``recovered_wall_s``, ``took_over``, ``detected_s``,
    ``regular_since_s``, ``last_output_s``, ``altitude_loss_m``),
    ``stop_on_node_failure``, the sim's counters and the plumbing (``domain_id``, ``namespace``: the
    graph's ROS namespace, null for none, ``offboard_port``, ...). ``status``: finished | degraded (finished
    with node failures) | node_died | node_hung | sim_failed | startup_timeout | timeout | interrupted |
    unclean_exit.
    """
    cfg = graph.cfg
    sim = mon.sim()
    start = _float(sim, "encounter_start_s")
    min_range = _float(sim, "min_range_m")
    t_min = _float(sim, "t_min_range_s")
    period = float(graph.params["resolution_supervisor"]["control_period_s"])
    k_d_stamp = mon.reference_stamp
    k_s_stamp = k_s_stamp_of(mon, period)

    def rel(t: float | None) -> float | None:
        return None if t is None or start is None else round(t - start, 9)

    collision = is_collision(min_range)
    outcome = "unknown" if min_range is None else classify(min_range, k_s_stamp is not None)
    return {
        "status": status,
        "outcome": outcome,
        "min_range_m": min_range,
        "t_min_range_s": t_min,
        "collision": collision if min_range is not None else None,
        "k_d_s": rel(k_d_stamp),
        "k_s_s": rel(k_s_stamp),
        "k_d_stamp_s": k_d_stamp,
        "k_s_stamp_s": k_s_stamp,
        "encounter_start_sim_s": start,
        "decision": mon.decision,
        "min_j_psi": mon.min_j_psi if math.isfinite(mon.min_j_psi) else None,
        "nodes_exit_codes": dict(exit_codes),
        "node_failures": [dataclasses.asdict(f) for f in failures],
        "stop_on_node_failure": cfg.stop_on_node_failure,
        "signing": signing_report(mon, cfg),
        "bag": None if cfg.record_dir is None else str(cfg.record_dir),
        "replay_command": cfg.replay_command,
        "recorder_summary": graph.recorder_summary(),
        "recording_complete": None if graph.recording_behind is None else not graph.recording_behind,
        "plot": None if plot is None else dict(plot),
        "encounter": cfg.encounter.to_dict(),
        "encounter_received": received_encounter(mon),
        "duration_s": cfg.fly_s,
        "rate": cfg.rate,
        "sim": {
            k: sim.get(k)
            for k in (
                "phase",
                "start_reason",
                "overruns",
                "max_step_lateness_ms",
                "achieved_real_time_factor",
                "frames",
                "instants",
                "steps_offboard",
                "steps_own_controller",
                "setpoints_received",
                "mode",
                "armed",
                "failsafe",
                "failsafe_at_s",
                "last_setpoint_s",
            )
        },
        "realtime": cfg.realtime,
        "nodes_scheduling": {n: mon.diagnostics.get(n, {}).get("scheduling") for n in NODES},
        "loop_timing": {
            n: {k: d[k] for k in LOOP_KEYS if k in d}
            for n in NODES
            if "loop_intervals" in (d := mon.diagnostics.get(n, {}))
        },
        "domain_id": cfg.domain_id,
        "namespace": cfg.namespace or None,
        "offboard_port": graph.offboard_port,
        "gcs_port": cfg.gcs_port or None,
        "log_dir": str(graph.log_dir),
        "wall_s": round(wall_s, 3),
    }


def received_encounter(mon: Monitor) -> dict[str, Any] | None:
    """The encounter record the monitor received on the graph's ``sim/encounter`` (the simulator's own
    account of what it flew: equal to ``encounter`` unless another graph's simulator cross-talked), or None."""
    if mon.encounter_json is None:
        return None
    try:
        return Encounter.from_json(mon.encounter_json).to_dict()
    except (SpiralAvoidError, ValueError, KeyError, TypeError):
        return {"unreadable": mon.encounter_json[:200]}


def signing_report(mon: Monitor, cfg: GraphConfig) -> dict[str, Any] | None:
    """None for unsigned links; else the state directory and each signed link's counters (frames accepted,
    ``signed``, and refused) from its node's last ``/diagnostics``, keyed ``mavlink_bridge``,
    ``quadrotor_sim.offboard``, ``quadrotor_sim.gcs``."""
    if cfg.signing_key is None:
        return None
    links: dict[str, dict[str, int | None]] = {}
    for node, prefix in cfg.signed_links():
        diag = mon.diagnostics.get(node, {})
        head = prefix or "mavlink_"  # the bridge reports mavlink_signed, ..., the sim offboard_signed, ...
        links[f"{node}.{prefix.rstrip('_')}" if prefix else node] = {
            k: int(v) if (v := diag.get(head + k, "")).isdigit() else None for k in SIGNING_COUNTER_KEYS
        }
    return {"state_dir": str(cfg.signing_dir), "links": links}


def print_outcome(rec: Mapping[str, Any], out: IO[str]) -> None:
    enc = rec["encounter"]
    print(
        f"encounter {enc['kind']} seed {enc['seed']}: t_cpa {enc['t_cpa_s']:.2f} s, r0 {enc['r0_m']:.2f} m, "
        f"flown {rec['duration_s']:.2f} s at rate {rec['rate']:g} ({rec['status']}, {rec['wall_s']:.1f} s wall)",
        file=out,
    )
    mr = rec["min_range_m"]
    print(
        f"  outcome: {rec['outcome']}"
        + (f"; minimum range {mr:.3f} m at t = {rec['t_min_range_s']:.2f} s" if mr is not None else ""),
        file=out,
    )
    d = rec["decision"]
    if d:
        print(f"  decision: {d.get('branch', '?')}: {d.get('explanation', '')}", file=out)
    else:
        print("  decision: none (no first detection)", file=out)
    kd, ks = rec["k_d_s"], rec["k_s_s"]
    print(
        f"  k_d = {'-' if kd is None else f'{kd:.3f} s'}, k_s = {'-' if ks is None else f'{ks:.3f} s'} "
        "(encounter time)",
        file=out,
    )
    sched = rec.get("nodes_scheduling") or {}
    if rec.get("realtime"):
        fifo = [n for n, s in sched.items() if s and s.startswith("SCHED_FIFO")]
        refused = {n: s for n, s in sched.items() if n not in fifo}
        print(f"  scheduling: SCHED_FIFO on {len(fifo)} of {len(sched)} nodes"
              + ("".join(f"\n    {n}: {s or 'no report'}" for n, s in refused.items())), file=out)
    for f in rec.get("node_failures") or []:
        when = "before the encounter" if f["encounter_time_s"] is None else f"t = {f['encounter_time_s']:.3f} s"
        loss = "" if f["altitude_loss_m"] is None else f"; altitude lost after it: {f['altitude_loss_m']:.3f} m"
        print(f"  node failure: {f['node']} {f['kind']} ({f['how']}) at {when}; took over: {f['took_over']}{loss}",
              file=out)
    bad = {n: c for n, c in rec["nodes_exit_codes"].items() if c != 0}
    print("  nodes: all exited cleanly" if not bad else f"  nodes: NOT clean: {bad}", file=out)
    if rec.get("bag"):
        summary = rec.get("recorder_summary")
        print(f"  bag: {rec['bag']}" + (f" ({summary})" if summary else ""), file=out)
    plot = rec.get("plot")
    if plot:
        if plot.get("path"):
            print(f"  plot: {plot['path']} ({plot['samples']} samples)", file=out)
        else:
            print(f"  plot: not written ({plot.get('error', 'no samples')})", file=out)
    print(f"  logs: {rec['log_dir']}", file=out)
    if rec.get("replay_command"):
        print(f"  replay it with: {rec['replay_command']}   "
              f"(python -m spiral_avoid.bags.replay {shlex.quote(str(rec['bag']))})", file=out)


def write_plot(mon: Monitor, graph: Graph) -> dict[str, Any]:
    """Build the FlightLog of the run from the monitor's series and draw it (``--plot``); returns its summary."""
    cfg = graph.cfg
    assert cfg.plot_path is not None
    dt = float(graph.params["resolution_supervisor"]["control_period_s"])
    sim = mon.sim()
    start = _float(sim, "encounter_start_s")
    if mon.flight is None or start is None:
        return {"path": None, "samples": 0, "error": "the encounter never started"}
    log = build_flight_log(
        mon.flight,
        encounter_start_s=start,
        dt=dt,
        duration_s=cfg.fly_s,
        k_d_stamp_s=mon.reference_stamp,
        k_s_stamp_s=k_s_stamp_of(mon, dt),
        min_range_m=_float(sim, "min_range_m"),
        t_min_range_s=_float(sim, "t_min_range_s"),
    )
    summary: dict[str, Any] = {"path": None, "samples": len(log.t), "k_d": log.k_d, "k_s": log.k_s,
                               "j_psi_samples": sum(1 for v in log.j_psi if math.isfinite(v)),
                               "states_received": len(mon.flight.states), "bad_states": mon.bad_states}
    if len(log.t) < 2:
        return {**summary, "error": f"only {len(log.t)} pose samples arrived"}
    from spiral_avoid.campaign.plots import plot_flight

    enc = cfg.encounter
    branch = (mon.decision or {}).get("branch", "no decision")
    title = (f"graph: {enc.kind} encounter seed {enc.seed} at rate {cfg.rate:g}: {branch}; "
             f"r_min = {log.min_range_m:.3f} m")
    plot_flight(log, cfg.plot_path, title=title, epsilon=float(graph.params["resolution_supervisor"]["epsilon"]))
    return {**summary, "path": str(cfg.plot_path)}


# --- main ------------------------------------------------------------------------------------------


class _Signals:
    def __init__(self) -> None:
        self.received: int | None = None
        self.count = 0

    def __call__(self, signum: int, frame: Any) -> None:
        self.received = signum
        self.count += 1


def run_graph(  # noqa: C901, PLR0915 (over the size limits: to be split)
    cfg: GraphConfig,
    *,
    quiet: bool = False,
    timeout_s: float | None = None,
    on_spin: Any = None,
    monitor_factory: Any = None,
) -> tuple[int, dict[str, Any]]:
    """Start the graph, fly the encounter, stop; returns (exit status, outcome record).

    ``on_spin(monitor, graph)`` (optional) is called after every monitor spin (benchmark hooks);
    ``monitor_factory()`` may supply a :class:`Monitor` subclass instance.
    """
    sigs = _Signals()
    old = {s: signal.signal(s, sigs) for s in (signal.SIGINT, signal.SIGTERM)}
    t_start = time.monotonic()
    graph = Graph(cfg)
    mon: Monitor | None = None
    status = "finished"
    code = 0
    exit_codes: dict[str, int | None] = {}
    tty = sys.stderr.isatty()
    watch = FailureWatch(graph, t_start)
    try:
        os.environ.update({k: graph.env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
        os.environ.pop("ROS_LOCALHOST_ONLY", None)
        graph.start()
        print(
            f"spiral-avoid-launch: domain {cfg.domain_id}"
            + (f", namespace {cfg.namespace}" if cfg.namespace else "")
            + f", MAVLink offboard udp:{graph.offboard_port}"
            + (f", GCS udpin:127.0.0.1:{cfg.gcs_port}" if cfg.gcs_port else "")
            + (f", MAVLink 2 signing on (timestamps in {cfg.signing_dir})" if cfg.signing_key is not None else "")
            + f", logs {graph.log_dir}",
            file=sys.stderr,
        )
        print("  started " + ", ".join(f"{n} (pid {p})" for n, p in graph.process_pids().items()), file=sys.stderr,
              flush=True)
        mon = monitor_factory() if monitor_factory is not None else Monitor(collect_flight=cfg.plot_path is not None,
                                                                            namespace=cfg.namespace)
        budget = timeout_s if timeout_s is not None else cfg.startup_timeout_s + 3.0 * cfg.fly_s / cfg.rate + 60.0
        next_status = 0.0
        while True:
            mon.spin(0.05)
            if on_spin is not None:
                on_spin(mon, graph)
            now = time.monotonic()
            if sigs.received is not None:
                status = "interrupted"
                code = 130 if sigs.received == signal.SIGINT else 143
                break
            phase = mon.sim().get("phase", "")
            new = watch.check(mon, now)
            stop = False
            for f in new:
                c = graph.children[f.node]
                # The flight goes on unless told otherwise, unless it is the simulator, or not flying yet.
                stop = stop or cfg.stop_on_node_failure or f.node == SIM or phase not in ("running", "finished")
                print(f"spiral-avoid-launch: {f.line()}; last lines of {c.log_path}:\n{c.tail()}", file=sys.stderr)
            if stop:
                died = any(f.kind == "died" for f in new)
                status, code = ("node_died" if died else "node_hung"), 1
                print("spiral-avoid-launch: stopping every node"
                      + (" (--stop-on-node-failure)" if cfg.stop_on_node_failure else ""), file=sys.stderr)
                break
            if new:
                print("spiral-avoid-launch: the flight goes on (--stop-on-node-failure stops it)", file=sys.stderr)
            if phase == "finished":
                break
            if phase == "failed":
                status, code = "sim_failed", 1
                break
            if phase not in ("running",) and now - t_start > cfg.startup_timeout_s + 15.0:
                status, code = "startup_timeout", 3
                missing = sorted(set(graph.waited_for()) - mon.reported())
                print(
                    f"spiral-avoid-launch: the encounter did not start within {cfg.startup_timeout_s:g} s "
                    f"(sim phase {phase or 'unknown'}; silent nodes: {', '.join(missing) or 'none'})",
                    file=sys.stderr,
                )
                break
            if now - t_start > budget:
                status, code = "timeout", 4
                print(f"spiral-avoid-launch: overall timeout ({budget:.0f} s wall)", file=sys.stderr)
                break
            if not quiet and now >= next_status:
                line = status_line(mon, cfg.fly_s)
                print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)
                next_status = now + (0.25 if tty else 2.0)
        # Late messages (final diagnostics, k_s) are already in; the recorder must have the sim's data of
        # the last instant too before the sim exits (a reliable writer's unacknowledged samples die with it).
        if status == "finished" and cfg.record_dir is not None:
            graph.recording_behind = wait_for_recording(
                mon, RECORDER_DRAIN_S, stop=lambda: sigs.received is not None or graph.children[SIM].poll() is not None
            )
            if graph.recording_behind:
                print(f"spiral-avoid-launch: warning: after {RECORDER_DRAIN_S:g} s the recorder still lacked "
                      f"messages of {', '.join(graph.recording_behind)} (the bag misses them)", file=sys.stderr)
        if tty and not quiet:
            print(file=sys.stderr)
        if status == "finished" and watch.failures:
            status, code = "degraded", 1  # flown to its end on what was left of the graph
        exit_codes = graph.stop()
        if code == 0 and any(c != 0 for c in exit_codes.values()):
            status, code = "unclean_exit", 1
        if mon is not None:
            for _ in range(5):
                mon.spin(0.01)
    finally:
        if mon is None or not exit_codes:
            exit_codes = graph.stop(grace_s=5.0) if graph.children else {}
        for s, h in old.items():
            signal.signal(s, h)
    assert mon is not None
    plot: dict[str, Any] | None = None
    if cfg.plot_path is not None:
        try:
            plot = write_plot(mon, graph)
        except Exception as exc:  # a failed plot never hides the outcome
            plot = {"path": None, "samples": 0, "error": f"{type(exc).__name__}: {exc}"}
        if not plot.get("path"):
            print(f"spiral-avoid-launch: no plot written: {plot.get('error')}", file=sys.stderr)
    failed = {f.node for f in watch.failures}
    for f in watch.failures:
        resolve_takeover(f, mon, failed)
        f.altitude_loss_m = altitude_loss(mon.own_down, f.sim_time_s)
    rec = outcome_record(
        mon, graph, status=status, exit_codes=exit_codes, wall_s=time.monotonic() - t_start, plot=plot,
        failures=watch.failures,
    )
    mon.close()
    return code, rec


# --- arguments and parameters, checked before anything starts -----------------------------------


class LaunchArgumentError(SpiralAvoidError):
    """A launcher argument or parameter a node would refuse (one line)."""


class _Parser(argparse.ArgumentParser):
    """argparse with its errors on one line (``prog: error: ...``), exit status 2."""

    def error(self, message: str) -> Any:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see --help)\n")


ARG_SPECS: dict[str, tuple[str, str]] = {
    "--seed": (SIM, "seed"),
    "--rate": (SIM, "real_time_factor"),
    "--duration": (SIM, "duration_s"),
    "--gcs-port": (SIM, "gcs_remote_port"),
    "--startup-timeout": (SIM, "startup_timeout_s"),
}
"""Launcher arguments that become a node parameter: the (node, key) whose spec checks them."""


def _node_spec(node: str, key: str) -> Any:
    """The spec of ``key`` as ``node`` declares it (its own keys, the shared schema, the run-time keys)."""
    spec = local_spec(node, key)
    if spec is None and node in SCHEMA:
        spec = spec_for(node, key)
    return spec


def check_args(args: argparse.Namespace) -> None:
    """The launcher's own arguments, with the specs of the node parameters they become; raises
    :class:`LaunchArgumentError` (or :class:`~spiral_avoid.core.errors.ParameterError`) in one line."""
    for flag, (node, key) in ARG_SPECS.items():
        value = getattr(args, flag.lstrip("-").replace("-", "_"))
        if value is not None:
            validate_value(flag, key, value, _node_spec(node, key))
    if args.duration is not None and not args.duration > 0.0:
        raise LaunchArgumentError("--duration must be > 0")
    if not args.startup_timeout > 0.0:
        raise LaunchArgumentError("--startup-timeout must be > 0 (the launcher's start-up deadline)")
    if args.timeout is not None and not (math.isfinite(args.timeout) and args.timeout > 0.0):
        raise LaunchArgumentError(f"--timeout must be a finite number of seconds > 0 (got {args.timeout!r})")
    if args.domain_id is not None and not 0 <= args.domain_id <= 101:
        raise LaunchArgumentError("--domain-id must lie in 0..101 (DDS port range)")
    try:
        check_namespace(args.namespace)
    except ValueError as exc:
        raise LaunchArgumentError(f"--namespace {exc}") from exc
    parse_compose(getattr(args, "compose", DEFAULT_COMPOSE))
    if args.record is not None and args.record.exists():
        raise LaunchArgumentError(f"--record {args.record}: already exists (the bag directory must be new)")
    if getattr(args, "foxglove", None) is not None:
        from spiral_avoid.viz.foxglove_live import check_port

        check_port(args.foxglove)
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise LaunchArgumentError(f"--plot {args.plot}: expected a .png file name")
    for flag, path in (("--log-dir", args.log_dir), ("--record", args.record), ("--plot", args.plot)):
        if path is not None:
            _check_creatable(flag, path, directory=flag != "--plot")
    if args.signing_state_dir is not None and args.signing_key is None:
        raise LaunchArgumentError("--signing-state-dir is only used with --signing-key")
    if args.signing_key is not None:
        load_secret_key(args.signing_key, param="--signing-key")
        _check_creatable("--signing-state-dir", args.signing_state_dir or default_signing_state_dir(), directory=True)


def _check_signing(cfg: GraphConfig, eff: Mapping[str, Mapping[str, Any]]) -> None:
    """Every signed link's key and timestamp file as its node will check them (``config_from_params``), each
    link with a timestamp file of its own that no running process holds. Files in the launcher's state
    directory are checked without it: the launcher creates it at start."""
    used: dict[Path, str] = {}
    for node, prefix in SIGNED_LINKS:
        values = eff[node]
        key = str(values.get(f"{prefix}signing_key_file", ""))
        ts = str(values.get(f"{prefix}signing_timestamp_file", ""))
        if not key or (prefix == "gcs_" and not int(values.get("gcs_remote_port", 0))):
            continue  # an unsigned link, or no GCS link at all
        link_id = int(values.get(f"{prefix}signing_link_id", SIGNING_LINK_IDS[prefix.rstrip("_") or node]))
        where = f"{node}.{prefix}signing_timestamp_file"
        if ts and Path(ts).parent == cfg.signing_dir and not cfg.signing_dir.is_dir():
            load_secret_key(key, param=f"{node}.{prefix}signing_key_file")
        else:
            config_from_params(key, link_id, ts, node=node, prefix=prefix)
        path = Path(ts).absolute()
        if path in used:
            raise ParameterError(f"{where}={ts!r}: also the timestamp file of {used[path]}; give each link its own")
        used[path] = where
        if _locked(path.with_name(path.name + ".lock")):
            raise ParameterError(f"{where}={ts!r}: in use by another process (another launch with the same "
                                 "--signing-state-dir?)")


def _locked(lock_path: Path) -> bool:
    """True if another process holds the ``flock`` a signing state takes on ``lock_path``."""
    try:
        fh = open(lock_path, "rb")  # noqa: SIM115 (closed below)
    except OSError:
        return False  # no lock file: nobody ever held it
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        fh.close()  # closing drops a lock we took
    return False


def _check_creatable(flag: str, path: Path, *, directory: bool) -> None:
    """``path`` can be created (or, a directory, is one): its nearest existing ancestor is a writable directory."""
    if path.exists():
        if directory and not path.is_dir():
            raise LaunchArgumentError(f"{flag} {path}: exists and is not a directory")
        return
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise LaunchArgumentError(f"{flag} {path}: cannot be created ({parent} is not a writable directory)")


def _file_local_values(path: Path) -> dict[str, dict[str, Any]]:
    """The node-local keys (beyond :data:`~spiral_avoid.core.params.SCHEMA`) a parameter file gives, per node
    of :data:`NODES` (``/**`` ones for every node); the file must have passed ``load_params``."""
    doc = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    out: dict[str, dict[str, Any]] = {n: {} for n in NODES}
    for section in (WILDCARD, *NODES):  # the node's own section after /**, as ROS merges them
        values = (doc.get(section) or {}).get("ros__parameters") or {}
        for node in NODES if section == WILDCARD else (section,):
            out[node].update({k: v for k, v in values.items() if k in LOCAL_SCHEMA.get(node, {})})
    return out


def _rule(node: str, build: Callable[[], Any]) -> None:
    """Run one of a node's own config checks (a core constructor); its error names the node."""
    try:
        build()
    except SpiralAvoidError as exc:
        msg = str(exc).removeprefix("vpc_controller: ")  # the VPC's own bounds check, run for another node
        raise ParameterError(msg if msg.startswith(f"{node}:") else f"{node}: {msg}") from exc
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{node}: {exc}") from exc


def check_graph_config(cfg: GraphConfig) -> None:
    """Every parameter each node of the graph will get, checked as the node checks it, before anything starts.

    The parameter file (``cfg.params_file`` or the package's) as the nodes read it (ROS types
    included), the launcher's overrides against each node's specs, then the nodes' cross-checks with
    :func:`~spiral_avoid.core.params.cross_check` and the core's own config constructors (the ones the nodes
    call). Raises :class:`ParameterError` in one line.
    """
    from spiral_avoid.core.decision import DecisionConfig
    from spiral_avoid.core.image_cue import ImageCueConfig, check_cue
    from spiral_avoid.core.rates import RateFilterConfig
    from spiral_avoid.core.size_rate import SizeFilterConfig
    from spiral_avoid.core.supervisor import SupervisorConfig
    from spiral_avoid.core.vpc_model import VPCConfig
    from spiral_avoid.sim.camera import CameraConfig
    from spiral_avoid.sim.plant import PlantConfig

    path = cfg.params_file or params_dir() / "spiral_avoid.yaml"
    params = load_params([path], local=file_local_specs(), ros_types=True)
    given = _file_local_values(path)
    overrides = launch_overrides(cfg, offboard_port=cfg.offboard_port or 1, waited_for=list(NODES))
    for node, body in overrides.items():
        for key, value in body["ros__parameters"].items():
            spec = _node_spec(node, key) if node in NODES else None
            if spec is None:
                raise ParameterError(f"launcher override: node '{node}' has no parameter '{key}'")
            check_ros_type(f"launcher override: {node}", key, value, spec)
            validate_value(f"launcher override: {node}", key, value, spec)
            given[node][key] = value
    eff = {n: {**params.get(n, {}), **given[n]} for n in NODES}
    for node in NODES:  # schema keys the overrides set replace the file's
        if node in SCHEMA:
            eff[node].update({k: v for k, v in overrides.get(node, {}).get("ros__parameters", {}).items()
                              if k in SCHEMA[node]})
    defaults = load_params()
    sup, vpc = eff[SUPERVISOR], eff["vpc_controller"]
    _rule("feature_ingest", lambda: (RateFilterConfig.from_params(eff["feature_ingest"]),
                                     SizeFilterConfig.from_params(eff["feature_ingest"])))
    dec = eff["avoidance_decision"]
    _rule("avoidance_decision", lambda: (DecisionConfig.from_params(dec), ImageCueConfig.from_params(dec),
                                         check_cue(str(dec["overtaking_cue"]))))
    _rule("vpc_controller", lambda: VPCConfig.from_params(vpc))
    if sup["guard_enabled"]:  # the supervisor node's refusal (resolution_supervisor.py)
        raise ParameterError(f"{SUPERVISOR}: 'guard_enabled' true is not supported by the node graph yet (guarded "
                             "mode runs in-process only: campaign, demo, replay); set it false")
    # The nodes that declare the VPC's command bounds themselves (defaults: the package's vpc_controller
    # values, not the file's) check them as the VPC does; every node's values pass the shared cross-checks.
    bounds: dict[str, dict[str, Any]] = {}
    for node, keys in ((SUPERVISOR, SUPERVISOR_VPC_KEYS), (BRIDGE, REGULAR_VPC_KEYS), (SIM, REGULAR_VPC_KEYS)):
        bounds[node] = {**defaults["vpc_controller"], **{k: eff[node][k] for k in keys if k in eff[node]}}
    for node in NODES:
        view = {**eff[node], **{k: v for k, v in bounds.get(node, {}).items() if k in REGULAR_VPC_KEYS}}
        cross_check(node, view)
    for node in bounds:
        _rule(node, functools.partial(VPCConfig.from_params, bounds[node]))
    _rule(SUPERVISOR, lambda: SupervisorConfig.from_params(sup, bounds[SUPERVISOR]))
    _check_signing(cfg, eff)
    simp = eff[SIM]
    _rule(SIM, lambda: (PlantConfig.from_params(simp), CameraConfig.from_params(simp),
                        EncounterConfig.from_params(simp), Encounter.from_json(str(simp["encounter_json"]))))


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="spiral-avoid-launch", description=__doc__.split("\n\n")[0] if __doc__ else "")
    ap.add_argument("--encounter", choices=KINDS, default="collision", help="encounter kind (default collision)")
    ap.add_argument("--seed", type=int, default=0, help="encounter seed (geometry and noise; default 0)")
    ap.add_argument("--rate", type=float, default=1.0, help="real-time factor of the sim (> 1 runs faster; default 1)")
    ap.add_argument(
        "--duration",
        type=float,
        default=None,
        help="encounter time to fly, s (default: the encounter's duration, t_cpa + margin)",
    )
    ap.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="DIR",
        help="record every topic of the run into the rosbag2 (MCAP) bag directory DIR (must not exist)",
    )
    ap.add_argument(
        "--plot", type=Path, default=None, metavar="FILE.png", help="draw the flight (tracks, J_psi*, range) into FILE"
    )
    ap.add_argument("--json", action="store_true", help="print the outcome as one JSON object on the last line")
    ap.add_argument(
        "--domain-id", type=int, default=None,
        help="ROS_DOMAIN_ID of the graph (0..101; default: a free one, locked for the run)",
    )
    ap.add_argument(
        "--namespace", default="", metavar="NS",
        help="ROS namespace of the whole graph (e.g. /uav1: topics /uav1/..., sim clock /uav1/clock), so that "
        "several launchers fly in one domain without cross-talk (default: none, the root namespace)",
    )
    ap.add_argument("--params-file", type=Path, default=None, help="ROS parameter file (default: the package's)")
    ap.add_argument("--log-dir", type=Path, default=None, help="where the node logs go (default: a new temp dir)")
    ap.add_argument("--startup-timeout", type=float, default=90.0, help="wall s for the graph to come up (default 90)")
    ap.add_argument("--timeout", type=float, default=None, help="overall wall-time limit, s")
    ap.add_argument("--gcs-port", type=int, default=0, help="also stream to a ground station on this UDP port")
    ap.add_argument("--quiet", action="store_true", help="no live status line (the start-up lines still go to stderr)")
    ap.add_argument(
        "--overtaking",
        choices=("auto", "true", "false"),
        default="auto",
        help="overtaking input of the decision: auto = avoidance_decision's cue from the image (default); "
        "true/false = manual override",
    )
    ap.add_argument(
        "--realtime",
        action="store_true",
        help="run the nodes under SCHED_FIFO (needs CAP_SYS_NICE or an rtprio limit; refused = normal scheduling, "
        "with a warning); lowers the 40 Hz period's jitter on a loaded machine",
    )
    ap.add_argument(
        "--compose",
        default=DEFAULT_COMPOSE,
        metavar="SPEC",
        help="run nodes together in one process and executor (spiral_avoid.nodes.container), still over topics: "
        "none (one process per node), all, avoidance (the four avoidance nodes; sim and bridge separate) or "
        "groups like feature_ingest+avoidance_decision,vpc_controller+resolution_supervisor "
        f"(default {DEFAULT_COMPOSE})",
    )
    ap.add_argument(
        "--stop-on-node-failure",
        action="store_true",
        help="stop every node when one dies or hangs (default: report it and keep the flight going to its end, "
        "the supervisor flying regular control)",
    )
    ap.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="sign the MAVLink links (simulator offboard and GCS, bridge) with the MAVLink 2 key in FILE "
        "(32 raw bytes or 64 hex digits, e.g. from 'openssl rand -hex 32'); unsigned and forged frames are refused",
    )
    ap.add_argument(
        "--signing-state-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="where each signed link keeps its timestamps across runs (default $XDG_STATE_HOME/spiral_avoid/signing, "
        "i.e. ~/.local/state/spiral_avoid/signing)",
    )
    ap.add_argument(
        "--foxglove",
        nargs="?",
        type=int,
        const=8765,
        default=None,
        metavar="PORT",
        help="serve the flight live to Foxglove over its WebSocket protocol on ws://127.0.0.1:PORT "
        "(default 8765; 0 = any free port, printed); layout in foxglove/spiral_avoid_layout.json",
    )
    return ap


def config_from_args(args: argparse.Namespace) -> GraphConfig:
    """The graph the arguments ask for, every argument and parameter checked (:func:`check_args`,
    :func:`check_graph_config`); raises :class:`~spiral_avoid.core.errors.SpiralAvoidError` in one line."""
    check_args(args)
    files = [args.params_file] if args.params_file is not None else None
    try:
        params = load_params(files, local=file_local_specs(), ros_types=True)
    except ParameterError as exc:
        raise ParameterError(f"{'--params-file: ' if files else ''}{exc}") from exc
    enc = generate_encounter(args.encounter, args.seed, EncounterConfig.from_params(params["quadrotor_sim"]))
    cfg = GraphConfig(
        encounter=enc,
        rate=float(args.rate),
        duration_s=args.duration,
        domain_id=default_domain_id() if args.domain_id is None else int(args.domain_id),
        params_file=args.params_file,
        log_dir=args.log_dir,
        startup_timeout_s=float(args.startup_timeout),
        gcs_port=int(args.gcs_port),
        record_dir=args.record,
        plot_path=args.plot,
        realtime=bool(args.realtime),
        overtaking=None if args.overtaking == "auto" else args.overtaking == "true",
        stop_on_node_failure=bool(args.stop_on_node_failure),
        signing_key=args.signing_key,
        signing_state_dir=args.signing_state_dir,
        namespace=check_namespace(args.namespace),
        compose=parse_compose(args.compose),
    )
    check_graph_config(cfg)
    return cfg


def main(argv: Sequence[str] | None = None) -> int:
    """``spiral-avoid-launch``."""
    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
    except SpiralAvoidError as exc:
        # One line, whatever the message: nothing has started.
        print(f"spiral-avoid-launch: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    live = None
    if args.foxglove is not None:
        from spiral_avoid.viz.foxglove_live import FoxgloveLive

        try:  # before the graph: a port in use is a one-line error and nothing starts
            live = FoxgloveLive(args.foxglove)
        except SpiralAvoidError as exc:
            print(f"spiral-avoid-launch: {' '.join(str(exc).split())}", file=sys.stderr)
            return 2
        print(f"spiral-avoid-launch: Foxglove live view on {live.url}", file=sys.stderr, flush=True)
    try:
        code, rec = run_graph(cfg, quiet=args.quiet, timeout_s=args.timeout,
                              on_spin=live.on_spin if live is not None else None)
    finally:
        if live is not None:
            live.close()
    if live is not None:
        rec["foxglove"] = live.report()
    print_outcome(rec, sys.stdout)
    if args.json:
        print(json.dumps(rec, sort_keys=True, allow_nan=False, default=str))
    sys.stdout.flush()
    return code


if __name__ == "__main__":
    sys.exit(main())

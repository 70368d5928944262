"""``spiral-avoid-launch``: the whole graph, six node processes over real DDS and UDP MAVLink.

``launch``/``launch_ros`` are not available from the registries here, so this is a small process
launcher of its own. It

* generates the encounter (``--encounter``, ``--seed``) with the same code and parameters as the
  campaign, and hands the simulator the exact record (``encounter_json``), so the graph flies
  precisely the encounter :class:`~spiral_avoid.campaign.encounter_run.EncounterRunner` would;
* gives the graph an environment of its own: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, a
  ``ROS_DOMAIN_ID`` (``--domain-id``, default ``1 + pid % 100``) and free UDP ports for MAVLink;
* starts ``sys.executable -m spiral_avoid.nodes.<name> --ros-args --params-file <params> -p
  use_sim_time:=true --params-file <launch overrides>`` for the five avoidance/bridge nodes and the
  simulator (which owns sim time, so it runs on the wall clock), each in its own session (process
  group) with its output in ``<log dir>/<name>.log`` and ``PR_SET_PDEATHSIG`` so that even a
  SIGKILLed launcher leaves no node behind;
* watches the graph from a monitor node in its own process (``spiral_avoid_launch_monitor``) and
  prints a live status line (phase, encounter time, supervisor mode, range, J_psi*) on stderr;
* when the simulator reports ``finished`` (or a node dies, or Ctrl-C / SIGTERM arrives) stops every
  child: SIGINT to its process group, up to ``--stop-timeout`` s, then SIGTERM, then SIGKILL;
* prints the outcome: minimum range, the decision (branch and explanation from
  ``/avoidance/decision``), ``k_d`` and ``k_s``, collision or not. With ``--json`` the last line of
  stdout is one JSON object (see :func:`outcome_record`).

Start-up sequencing: node start-up is slow (each Python is re-executed once by the ROS wheels'
bootstrapper, then imports CasADi and builds the VPC), so the simulator holds sim time at 0 until
every other node has reported on ``/diagnostics`` (``wait_for_nodes``: the node is constructed and
spinning), then runs a pre-roll with the vehicle parked in its trimmed initial state while the
bridge arms it and engages OFFBOARD over MAVLink (PX4's rule: > 2 Hz of setpoints for 1 s of sim
time), and starts the encounter clock 0.5 s of sim time after OFFBOARD engaged. Encounter time =
sim time - ``encounter_start_s``; all times this launcher reports (``k_d_s``, ``k_s_s``,
``t_min_range_s``) are encounter times, so they compare directly with the in-process run; the raw
sim-time stamps are reported too.

Exit status: 0 when the encounter finished and every node exited cleanly (status 0) when asked,
1 when a node died or did not stop cleanly, 3 on a start-up timeout, 4 on an overall timeout,
130 / 143 when interrupted by SIGINT / SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml

from spiral_avoid.core.params import load_params, params_dir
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
COLLISION_RADIUS_M = 0.25
"""Table I: a minimum range below this is a collision (the campaign's rule)."""
_PR_SET_PDEATHSIG = 1


# --- small helpers -------------------------------------------------------------------------------


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that is free right now (the kernel's choice for port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def default_domain_id() -> int:
    """1..100 from the launcher's pid (0, everyone's default, is never used; DDS ports cap the id)."""
    return 1 + os.getpid() % 100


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


def overtaking_at_detection(enc: Encounter, params: Mapping[str, Mapping[str, Any]]) -> bool:
    """The campaign's ground-truth overtaking flag at the nominal first detection (unavoided path).

    In-process the flag is evaluated per frame; avoidance_decision reads it as a parameter at k_d,
    i.e. at frame ``min_frames_for_rate - 1`` (0.4 s), before which the vehicle flies straight.
    """
    from spiral_avoid.campaign.encounter_run import overtaking_flag

    t = (int(params["feature_ingest"]["min_frames_for_rate"]) - 1) * float(params["feature_ingest"]["image_period_s"])

    @dataclass
    class _Own:
        position: Any

    flag = overtaking_flag(enc.own_heading_rad, enc.own_speed_mps)
    return bool(
        flag(
            _Own(enc.own_unavoided_position_at(t)),
            enc.intruder_position_at(t),
            np.asarray(enc.intruder_velocity_ned, dtype=float),
        )
    )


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
    """avoidance_decision's overtaking cue; None = the ground-truth flag at detection."""
    offboard_port: int | None = None
    """UDP port the bridge listens on (and the sim sends to); None = a free one."""
    sim_overrides: dict[str, Any] = field(default_factory=dict)
    node_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def fly_s(self) -> float:
        return self.encounter.duration_s if self.duration_s is None else float(self.duration_s)


class Graph:
    """The six node processes of one run: start, watch, stop (no orphans)."""

    def __init__(self, cfg: GraphConfig) -> None:
        self.cfg = cfg
        self.params_file = cfg.params_file or params_dir() / "spiral_avoid.yaml"
        self.log_dir = cfg.log_dir or Path(tempfile.mkdtemp(prefix="spiral_avoid_launch_"))
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = graph_env(cfg.domain_id)
        self.offboard_port = cfg.offboard_port or free_udp_port()
        self.children: dict[str, Child] = {}
        self.overrides_file = self.log_dir / "launch_overrides.yaml"

    def overrides(self) -> dict[str, Any]:
        """The launcher's per-node parameters (written as a ROS params file)."""
        cfg = self.cfg
        overtaking = cfg.overtaking
        if overtaking is None:
            overtaking = overtaking_at_detection(cfg.encounter, load_params())
        sim: dict[str, Any] = {
            "encounter_json": cfg.encounter.to_json(),
            "duration_s": float(cfg.fly_s),
            "real_time_factor": float(cfg.rate),
            "offboard_local_port": 0,
            "offboard_remote_port": self.offboard_port,
            "gcs_local_port": 0,
            "gcs_remote_port": int(cfg.gcs_port),
            "wait_for_nodes": ",".join(n for n in NODES if n != SIM),
            "startup_timeout_s": float(cfg.startup_timeout_s),
            "wait_for_offboard": True,
            **cfg.sim_overrides,
        }
        out: dict[str, Any] = {
            SIM: {"ros__parameters": sim},
            "mavlink_bridge": {"ros__parameters": {"listen_port": self.offboard_port}},
            "avoidance_decision": {"ros__parameters": {"overtaking": bool(overtaking)}},
        }
        for node, values in cfg.node_overrides.items():
            out.setdefault(node, {"ros__parameters": {}})["ros__parameters"].update(values)
        return out

    def command(self, name: str) -> list[str]:
        cmd = [sys.executable, "-m", f"spiral_avoid.nodes.{name}", "--ros-args", "--params-file", str(self.params_file)]
        if name != SIM:
            cmd += ["-p", "use_sim_time:=true"]
        return [*cmd, "--params-file", str(self.overrides_file)]

    def start(self) -> None:
        """Write the overrides and start every node (before any rclpy thread exists in this process)."""
        self.overrides_file.write_text(yaml.safe_dump(self.overrides(), width=1_000_000, sort_keys=True))
        for name in NODES:
            log_path = self.log_dir / f"{name}.log"
            log_file = log_path.open("wb")
            popen = subprocess.Popen(
                self.command(name),
                stdin=subprocess.DEVNULL,
                stdout=log_file,
                stderr=subprocess.STDOUT,
                env=self.env,
                start_new_session=True,
                preexec_fn=_die_with_parent,
            )
            self.children[name] = Child(name, popen, log_path, log_file)

    def dead(self) -> list[Child]:
        """Children that have exited."""
        return [c for c in self.children.values() if c.poll() is not None]

    def pids(self) -> dict[str, int]:
        return {n: c.pid for n, c in self.children.items()}

    def stop(self, *, grace_s: float = 10.0, term_s: float = 3.0) -> dict[str, int | None]:
        """SIGINT every live child's process group, wait, then SIGTERM, then SIGKILL; returns the exit codes."""
        for sig, wait_s in ((signal.SIGINT, grace_s), (signal.SIGTERM, term_s), (signal.SIGKILL, 5.0)):
            live = [c for c in self.children.values() if c.poll() is None]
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
        for c in self.children.values():
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(c.pid, signal.SIGKILL)  # anything left in the child's group (it had none)
            c.log_file.close()
        return {n: c.exit_code for n, c in self.children.items()}


# --- the monitor -------------------------------------------------------------------------------


class Monitor:
    """A node in the launcher process that follows the graph (own rclpy context, no signal handlers)."""

    def __init__(self, *, node_name: str = "spiral_avoid_launch_monitor") -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.parameter import Parameter
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64, String

        from spiral_avoid.nodes import topics

        self.context = rclpy.Context()  # type: ignore[attr-defined]
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(node_name, context=self.context, parameter_overrides=[Parameter("use_sim_time", value=True)])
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
        for msg_type, topic, cb in (
            (DiagnosticArray, topics.DIAGNOSTICS, self._on_diag),
            (String, topics.MODE, self._on_mode),
            (Float64, topics.J_PSI, self._on_j_psi),
            (Float64, topics.TRUTH_RANGE, self._on_range),
            (DiagnosticStatus, topics.DECISION, self._on_decision),
            (JointState, topics.REFERENCE, self._on_reference),
            (String, topics.ENCOUNTER, self._on_encounter),
        ):
            self.node.create_subscription(msg_type, topic.name, cb, topics.qos_for(topic))

    # callbacks
    def _on_diag(self, msg: Any) -> None:
        for st in msg.status:
            values = {str(kv.key): str(kv.value) for kv in st.values}
            values["_level"] = str(int.from_bytes(st.level, "little") if isinstance(st.level, bytes) else st.level)
            values["_message"] = str(st.message)
            name = str(st.name).lstrip("/")
            self.diagnostics[name] = values
            self.diag_wall[name] = time.monotonic()

    def _on_mode(self, msg: Any) -> None:
        self.mode = str(msg.data)
        self.mode_sim_t.setdefault(self.mode, self.sim_time_s())

    def _on_j_psi(self, msg: Any) -> None:
        self.j_psi = float(msg.data)
        if math.isfinite(self.j_psi):
            self.min_j_psi = min(self.min_j_psi, self.j_psi)

    def _on_range(self, msg: Any) -> None:
        self.range_m = float(msg.data)

    def _on_decision(self, msg: Any) -> None:
        values = {str(kv.key): str(kv.value) for kv in msg.values}
        self.decision = {"explanation": str(msg.message), **values}

    def _on_reference(self, msg: Any) -> None:
        self.reference_stamp = float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)

    def _on_encounter(self, msg: Any) -> None:
        self.encounter_json = str(msg.data)

    # queries
    def spin(self, timeout_s: float) -> None:
        self.executor.spin_once(timeout_sec=timeout_s)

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


def outcome_record(
    mon: Monitor, graph: Graph, *, status: str, exit_codes: Mapping[str, int | None], wall_s: float
) -> dict[str, Any]:
    """The run's outcome. Times are encounter times (s since the encounter start); ``*_stamp_s`` raw sim time.

    Keys: ``status``, ``outcome`` (collision | successful | unsuccessful, the campaign's rule),
    ``min_range_m``, ``t_min_range_s``, ``collision``, ``k_d_s``, ``k_s_s`` (null when it did not
    happen), ``decision`` (branch, explanation, rules, ... from /avoidance/decision; null if none),
    ``min_j_psi``, ``nodes_exit_codes``, ``encounter`` (the record), the sim's counters and the plumbing.
    """
    cfg = graph.cfg
    sim = mon.sim()
    start = _float(sim, "encounter_start_s")
    min_range = _float(sim, "min_range_m")
    t_min = _float(sim, "t_min_range_s")
    period = float(load_params()["resolution_supervisor"]["control_period_s"])
    k_d_stamp = mon.reference_stamp
    k_s_stamp: float | None = None
    sup = mon.diagnostics.get("resolution_supervisor", {})
    if sup.get("k_s", "").strip().lstrip("-").isdigit():
        k_s_stamp = int(sup["k_s"]) * period
    elif "resolved" in mon.mode_sim_t:
        k_s_stamp = mon.mode_sim_t["resolved"]

    def rel(t: float | None) -> float | None:
        return None if t is None or start is None else round(t - start, 9)

    collision = min_range is not None and min_range < COLLISION_RADIUS_M
    if min_range is None:
        outcome = "unknown"
    elif collision:
        outcome = "collision"
    else:
        outcome = "successful" if k_s_stamp is not None else "unsuccessful"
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
        "encounter": cfg.encounter.to_dict(),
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
                "steps_offboard",
                "steps_own_controller",
                "setpoints_received",
                "mode",
                "armed",
                "failsafe",
            )
        },
        "domain_id": cfg.domain_id,
        "offboard_port": graph.offboard_port,
        "gcs_port": cfg.gcs_port or None,
        "log_dir": str(graph.log_dir),
        "wall_s": round(wall_s, 3),
    }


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
    bad = {n: c for n, c in rec["nodes_exit_codes"].items() if c != 0}
    print("  nodes: all exited cleanly" if not bad else f"  nodes: NOT clean: {bad}", file=out)
    print(f"  logs: {rec['log_dir']}", file=out)


# --- main ------------------------------------------------------------------------------------------


class _Signals:
    def __init__(self) -> None:
        self.received: int | None = None
        self.count = 0

    def __call__(self, signum: int, frame: Any) -> None:
        self.received = signum
        self.count += 1


def run_graph(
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
    try:
        os.environ.update({k: graph.env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
        os.environ.pop("ROS_LOCALHOST_ONLY", None)
        graph.start()
        print(
            f"spiral-avoid-launch: domain {cfg.domain_id}, MAVLink offboard udp:{graph.offboard_port}"
            + (f", GCS udpin:127.0.0.1:{cfg.gcs_port}" if cfg.gcs_port else "")
            + f", logs {graph.log_dir}",
            file=sys.stderr,
        )
        print("  started " + ", ".join(f"{n} (pid {p})" for n, p in graph.pids().items()), file=sys.stderr, flush=True)
        mon = monitor_factory() if monitor_factory is not None else Monitor()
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
            dead = graph.dead()
            if dead:
                status = "node_died"
                code = 1
                for c in dead:
                    print(
                        f"spiral-avoid-launch: node {c.name} (pid {c.pid}) exited with status {c.exit_code}; "
                        f"last lines of {c.log_path}:\n{c.tail()}",
                        file=sys.stderr,
                    )
                break
            phase = mon.sim().get("phase", "")
            if phase == "finished":
                break
            if phase == "failed":
                status, code = "sim_failed", 1
                break
            if phase not in ("running",) and now - t_start > cfg.startup_timeout_s + 15.0:
                status, code = "startup_timeout", 3
                missing = sorted(set(NODES) - mon.reported())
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
        # Late messages (final diagnostics, k_s) are already in; stop the nodes.
        if tty and not quiet:
            print(file=sys.stderr)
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
    rec = outcome_record(mon, graph, status=status, exit_codes=exit_codes, wall_s=time.monotonic() - t_start)
    mon.close()
    return code, rec


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="spiral-avoid-launch", description=__doc__.split("\n\n")[0] if __doc__ else "")
    ap.add_argument("--encounter", choices=KINDS, default="collision", help="encounter kind (default collision)")
    ap.add_argument("--seed", type=int, default=0, help="encounter seed (geometry and noise; default 0)")
    ap.add_argument("--rate", type=float, default=1.0, help="real-time factor of the sim (> 1 runs faster; default 1)")
    ap.add_argument(
        "--duration",
        type=float,
        default=None,
        help="encounter time to fly, s (default: the encounter's duration, t_cpa + margin)",
    )
    ap.add_argument("--record", type=Path, default=None, metavar="DIR", help="record the run into DIR (reserved)")
    ap.add_argument("--json", action="store_true", help="print the outcome as one JSON object on the last line")
    ap.add_argument(
        "--domain-id", type=int, default=None, help="ROS_DOMAIN_ID of the graph (0..101; default 1 + pid %% 100)"
    )
    ap.add_argument("--params-file", type=Path, default=None, help="ROS parameter file (default: the package's)")
    ap.add_argument("--log-dir", type=Path, default=None, help="where the node logs go (default: a new temp dir)")
    ap.add_argument("--startup-timeout", type=float, default=90.0, help="wall s for the graph to come up (default 90)")
    ap.add_argument("--timeout", type=float, default=None, help="overall wall-time limit, s")
    ap.add_argument("--gcs-port", type=int, default=0, help="also stream to a ground station on this UDP port")
    ap.add_argument("--quiet", action="store_true", help="no live status line (the start-up lines still go to stderr)")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """``spiral-avoid-launch``."""
    args = build_parser().parse_args(argv)
    if not (args.rate > 0.0 and math.isfinite(args.rate)):
        print("spiral-avoid-launch: --rate must be > 0", file=sys.stderr)
        return 2
    if args.duration is not None and not args.duration > 0.0:
        print("spiral-avoid-launch: --duration must be > 0", file=sys.stderr)
        return 2
    domain = default_domain_id() if args.domain_id is None else int(args.domain_id)
    if not 0 <= domain <= 101:
        print("spiral-avoid-launch: --domain-id must lie in 0..101 (DDS port range)", file=sys.stderr)
        return 2
    params = load_params([args.params_file]) if args.params_file is not None else load_params()
    enc = generate_encounter(args.encounter, args.seed, EncounterConfig.from_params(params["quadrotor_sim"]))
    if args.record is not None:
        print(
            f"spiral-avoid-launch: note: --record {args.record} accepted, but recording is not implemented yet "
            "in the launcher; nothing is recorded",
            file=sys.stderr,
        )
    cfg = GraphConfig(
        encounter=enc,
        rate=float(args.rate),
        duration_s=args.duration,
        domain_id=domain,
        params_file=args.params_file,
        log_dir=args.log_dir,
        startup_timeout_s=float(args.startup_timeout),
        gcs_port=int(args.gcs_port),
    )
    code, rec = run_graph(cfg, quiet=args.quiet, timeout_s=args.timeout)
    print_outcome(rec, sys.stdout)
    if args.json:
        print(json.dumps(rec, sort_keys=True, allow_nan=False, default=str))
    sys.stdout.flush()
    return code


if __name__ == "__main__":
    sys.exit(main())

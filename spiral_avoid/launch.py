"""``spiral-avoid-launch``: the whole graph, six node processes over real DDS and UDP MAVLink.

``launch``/``launch_ros`` are not available from the registries here, so this is a small process
launcher of its own (the package :mod:`spiral_avoid.launcher`, one module per concern; this module is the
command line and the run). It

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
import json
import os
import signal
import sys
import time
from collections.abc import Sequence
from typing import Any

from spiral_avoid.core.errors import SpiralAvoidError
from spiral_avoid.launcher import args as _args
from spiral_avoid.launcher.args import (
    ARG_SPECS,
    LaunchArgumentError,
    check_args,
    check_graph_config,
    config_from_args,
)
from spiral_avoid.launcher.config import (
    AVOIDANCE_NODES,
    BRIDGE,
    COMPOSE_PRESETS,
    CONTAINER_MODULE,
    DEFAULT_COMPOSE,
    HEARTBEAT_PERIOD_S,
    MONITOR,
    NODES,
    RECORDER,
    RECORDER_DRAIN_S,
    RECORDER_REPORT_PERIOD_S,
    SIGNED_LINKS,
    SIM,
    SUPERVISOR,
    SUPERVISOR_HEARTBEAT_TIMEOUT_S,
    GraphConfig,
    default_domain_id,
    default_signing_state_dir,
    graph_topics,
    launch_overrides,
    namespaced_sections,
    parse_compose,
    signing_timestamp_file,
)
from spiral_avoid.launcher.failures import (
    HANG_TIMEOUT_S,
    FailureWatch,
    NodeFailure,
    altitude_loss,
    resolve_takeover,
    took_over,
)
from spiral_avoid.launcher.flight_plot import FlightSeries, build_flight_log, write_plot
from spiral_avoid.launcher.graph import Graph
from spiral_avoid.launcher.monitor import (
    Monitor,
    recording_behind,
    sim_data_counts,
    status_line,
    wait_for_recording,
)
from spiral_avoid.launcher.processes import Child, free_udp_port, graph_env, process_state, signal_name
from spiral_avoid.launcher.report import (
    LOOP_KEYS,
    SIGNING_COUNTER_KEYS,
    k_s_stamp_of,
    outcome_record,
    print_outcome,
    received_encounter,
    signing_report,
)

__all__ = [  # what other modules and the tests use from here (it lives in spiral_avoid.launcher)
    "ARG_SPECS",
    "AVOIDANCE_NODES",
    "BRIDGE",
    "COMPOSE_PRESETS",
    "CONTAINER_MODULE",
    "DEFAULT_COMPOSE",
    "HANG_TIMEOUT_S",
    "HEARTBEAT_PERIOD_S",
    "LOOP_KEYS",
    "MONITOR",
    "NODES",
    "RECORDER",
    "RECORDER_DRAIN_S",
    "RECORDER_REPORT_PERIOD_S",
    "SIGNED_LINKS",
    "SIGNING_COUNTER_KEYS",
    "SIM",
    "SUPERVISOR",
    "SUPERVISOR_HEARTBEAT_TIMEOUT_S",
    "Child",
    "FailureWatch",
    "FlightSeries",
    "Graph",
    "GraphConfig",
    "LaunchArgumentError",
    "Monitor",
    "NodeFailure",
    "altitude_loss",
    "build_flight_log",
    "build_parser",
    "check_args",
    "check_graph_config",
    "config_from_args",
    "default_domain_id",
    "default_signing_state_dir",
    "free_udp_port",
    "graph_env",
    "graph_topics",
    "k_s_stamp_of",
    "launch_overrides",
    "main",
    "namespaced_sections",
    "outcome_record",
    "parse_compose",
    "print_outcome",
    "process_state",
    "received_encounter",
    "recording_behind",
    "resolve_takeover",
    "run_graph",
    "signal_name",
    "signing_report",
    "signing_timestamp_file",
    "sim_data_counts",
    "status_line",
    "took_over",
    "wait_for_recording",
    "write_plot",
]


class _Signals:
    def __init__(self) -> None:
        self.received: int | None = None
        self.count = 0

    def __call__(self, signum: int, frame: Any) -> None:
        self.received = signum
        self.count += 1


def _announce(cfg: GraphConfig, graph: Graph) -> None:
    """The start-up lines on stderr: domain, namespace, ports, signing, logs, and every child's pid."""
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


def _failure_stop(cfg: GraphConfig, graph: Graph, new: Sequence[NodeFailure], phase: str) -> tuple[str, int] | None:
    """Report each new node failure on stderr; the (status, exit status) that stops the flight now, or None
    when it goes on (it stops with ``--stop-on-node-failure``, for the simulator, and before the encounter)."""
    stop = False
    for f in new:
        c = graph.children[f.node]
        # The flight goes on unless told otherwise, unless it is the simulator, or not flying yet.
        stop = stop or cfg.stop_on_node_failure or f.node == SIM or phase not in ("running", "finished")
        print(f"spiral-avoid-launch: {f.line()}; last lines of {c.log_path}:\n{c.tail()}", file=sys.stderr)
    if stop:
        died = any(f.kind == "died" for f in new)
        print("spiral-avoid-launch: stopping every node"
              + (" (--stop-on-node-failure)" if cfg.stop_on_node_failure else ""), file=sys.stderr)
        return ("node_died" if died else "node_hung"), 1
    if new:
        print("spiral-avoid-launch: the flight goes on (--stop-on-node-failure stops it)", file=sys.stderr)
    return None


def _phase_stop(cfg: GraphConfig, graph: Graph, mon: Monitor, phase: str, elapsed_s: float,
                budget_s: float) -> tuple[str, int] | None:
    """The (status, exit status) that ends the flight after ``elapsed_s`` of wall time in sim ``phase``: it
    finished, the sim failed, start-up or overall timeout (``budget_s``, wall); None while it runs."""
    if phase == "finished":
        return "finished", 0
    if phase == "failed":
        return "sim_failed", 1
    if phase not in ("running",) and elapsed_s > cfg.startup_timeout_s + 15.0:
        missing = sorted(set(graph.waited_for()) - mon.reported())
        print(
            f"spiral-avoid-launch: the encounter did not start within {cfg.startup_timeout_s:g} s "
            f"(sim phase {phase or 'unknown'}; silent nodes: {', '.join(missing) or 'none'})",
            file=sys.stderr,
        )
        return "startup_timeout", 3
    if elapsed_s > budget_s:
        print(f"spiral-avoid-launch: overall timeout ({budget_s:.0f} s wall)", file=sys.stderr)
        return "timeout", 4
    return None


def _fly(cfg: GraphConfig, graph: Graph, mon: Monitor, watch: FailureWatch, sigs: _Signals, *, t_start: float,
         budget_s: float, quiet: bool, tty: bool, on_spin: Any) -> tuple[str, int]:
    """Follow the graph until the flight ends; returns (status, exit status). Prints failures and, unless
    ``quiet``, the live status line (``t_start``: monotonic s of the launch, ``budget_s``: its wall-time limit)."""
    next_status = 0.0
    while True:
        mon.spin(0.05)
        if on_spin is not None:
            on_spin(mon, graph)
        now = time.monotonic()
        if sigs.received is not None:
            return "interrupted", 130 if sigs.received == signal.SIGINT else 143
        phase = mon.sim().get("phase", "")
        end = _failure_stop(cfg, graph, watch.check(mon, now), phase)
        if end is None:
            end = _phase_stop(cfg, graph, mon, phase, now - t_start, budget_s)
        if end is not None:
            return end
        if not quiet and now >= next_status:
            line = status_line(mon, cfg.fly_s)
            print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)
            next_status = now + (0.25 if tty else 2.0)


def _drain_recording(graph: Graph, mon: Monitor, sigs: _Signals) -> None:
    """Wait (up to :data:`RECORDER_DRAIN_S`) until the recorder has the sim's data of the last instant too,
    before the sim exits (a reliable writer's unacknowledged samples die with it); warn if it has not."""
    graph.recording_behind = wait_for_recording(
        mon, RECORDER_DRAIN_S, stop=lambda: sigs.received is not None or graph.children[SIM].poll() is not None
    )
    if graph.recording_behind:
        print(f"spiral-avoid-launch: warning: after {RECORDER_DRAIN_S:g} s the recorder still lacked "
              f"messages of {', '.join(graph.recording_behind)} (the bag misses them)", file=sys.stderr)


def _plot(mon: Monitor, graph: Graph) -> dict[str, Any]:
    """``--plot``: draw the flight; a failed plot is reported (stderr, ``error``), never hides the outcome."""
    try:
        plot = write_plot(mon, graph)
    except Exception as exc:  # a failed plot never hides the outcome
        plot = {"path": None, "samples": 0, "error": f"{type(exc).__name__}: {exc}"}
    if not plot.get("path"):
        print(f"spiral-avoid-launch: no plot written: {plot.get('error')}", file=sys.stderr)
    return plot


def _outcome(mon: Monitor, graph: Graph, watch: FailureWatch, *, status: str,
             exit_codes: dict[str, int | None], t_start: float) -> dict[str, Any]:
    """The plot (``--plot``), what took over after each failure, and the outcome record (:func:`outcome_record`)."""
    plot = _plot(mon, graph) if graph.cfg.plot_path is not None else None
    failed = {f.node for f in watch.failures}
    for f in watch.failures:
        resolve_takeover(f, mon, failed)
        f.altitude_loss_m = altitude_loss(mon.own_down, f.sim_time_s)
    return outcome_record(
        mon, graph, status=status, exit_codes=exit_codes, wall_s=time.monotonic() - t_start, plot=plot,
        failures=watch.failures,
    )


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
    watch = FailureWatch(graph, t_start)
    try:
        os.environ.update({k: graph.env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
        os.environ.pop("ROS_LOCALHOST_ONLY", None)
        graph.start()
        _announce(cfg, graph)
        mon = monitor_factory() if monitor_factory is not None else Monitor(collect_flight=cfg.plot_path is not None,
                                                                            namespace=cfg.namespace)
        budget = timeout_s if timeout_s is not None else cfg.startup_timeout_s + 3.0 * cfg.fly_s / cfg.rate + 60.0
        status, code = _fly(cfg, graph, mon, watch, sigs, t_start=t_start, budget_s=budget, quiet=quiet, tty=tty,
                            on_spin=on_spin)
        # Late messages (final diagnostics, k_s) are already in; the recorder must have the sim's data of
        # the last instant too before the sim exits (a reliable writer's unacknowledged samples die with it).
        if status == "finished" and cfg.record_dir is not None:
            _drain_recording(graph, mon, sigs)
        if tty and not quiet:
            print(file=sys.stderr)
        if status == "finished" and watch.failures:
            status, code = "degraded", 1  # flown to its end on what was left of the graph
        exit_codes = graph.stop()
        if code == 0 and any(c != 0 for c in exit_codes.values()):
            status, code = "unclean_exit", 1
        for _ in range(5):
            mon.spin(0.01)
    finally:
        if mon is None or not exit_codes:
            exit_codes = graph.stop(grace_s=5.0) if graph.children else {}
        for s, h in old.items():
            signal.signal(s, h)
    assert mon is not None
    rec = _outcome(mon, graph, watch, status=status, exit_codes=exit_codes, t_start=t_start)
    mon.close()
    return code, rec


def build_parser() -> argparse.ArgumentParser:
    """The ``spiral-avoid-launch`` argument parser (:func:`spiral_avoid.launcher.args.build_parser`), described
    by this module's first paragraph."""
    return _args.build_parser(__doc__.split("\n\n")[0] if __doc__ else "")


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

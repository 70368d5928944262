"""Node failures (fail-operational): children that died or hung during a run (:class:`FailureWatch`), and
what kept the vehicle flying after each (:func:`resolve_takeover`, :func:`took_over`, :func:`altitude_loss`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from spiral_avoid.launcher.config import AVOIDANCE_NODES, BRIDGE, RECORDER, SIM, SUPERVISOR
from spiral_avoid.launcher.diagnostics import diag_float
from spiral_avoid.launcher.graph import Graph
from spiral_avoid.launcher.monitor import Monitor
from spiral_avoid.launcher.processes import process_state, signal_name

HANG_TIMEOUT_S = 3.0
"""Wall s without a ``/diagnostics`` report after which the launcher reports a live node as hung (every
node reports at least once a second; a stopped process is reported at once)."""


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
        start = diag_float(mon.sim(), "encounter_start_s")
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
    start = diag_float(sim, "encounter_start_s")
    sup = mon.diagnostics.get(SUPERVISOR, {})

    def rel(key: str) -> float | None:
        t = diag_float(sup, key)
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
        until = diag_float(sup, "regular_fallback_until_s")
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

"""The outcome of a run: the record (:func:`outcome_record`; encounter times, the nodes' exit codes, failures,
signing counters, ...) and its printed summary (:func:`print_outcome`)."""

from __future__ import annotations

import dataclasses
import math
import shlex
from collections.abc import Mapping, Sequence
from typing import IO, TYPE_CHECKING, Any

from spiral_avoid.core.errors import SpiralAvoidError
from spiral_avoid.core.outcome import classify, is_collision
from spiral_avoid.launcher.config import NODES, GraphConfig
from spiral_avoid.launcher.diagnostics import diag_float
from spiral_avoid.sim.encounters import Encounter

if TYPE_CHECKING:  # annotations only (the failure watch and the monitor import the plot, which imports k_s_stamp_of)
    from spiral_avoid.launcher.failures import NodeFailure
    from spiral_avoid.launcher.graph import Graph
    from spiral_avoid.launcher.monitor import Monitor

SIGNING_COUNTER_KEYS = ("signed", "unsigned_rejected", "bad_signature", "replayed", "too_old")
"""The counters of a signed link in its node's ``/diagnostics`` (``<prefix>signed``, ...), copied into ``signing``."""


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
    start = diag_float(sim, "encounter_start_s")
    min_range = diag_float(sim, "min_range_m")
    t_min = diag_float(sim, "t_min_range_s")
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

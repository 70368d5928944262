"""The flight plot (``--plot``): the series the monitor collects (:class:`FlightSeries`), the
:class:`~spiral_avoid.sim.closed_loop.FlightLog` built from them (:func:`build_flight_log`, encounter time)
and its drawing (:func:`write_plot`)."""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from spiral_avoid.launcher.diagnostics import diag_float
from spiral_avoid.launcher.report import k_s_stamp_of
from spiral_avoid.sim.closed_loop import FlightLog

if TYPE_CHECKING:  # annotations only: the monitor collects a FlightSeries
    from spiral_avoid.launcher.graph import Graph
    from spiral_avoid.launcher.monitor import Monitor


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

def write_plot(mon: Monitor, graph: Graph) -> dict[str, Any]:
    """Build the FlightLog of the run from the monitor's series and draw it (``--plot``); returns its summary."""
    cfg = graph.cfg
    assert cfg.plot_path is not None
    dt = float(graph.params["resolution_supervisor"]["control_period_s"])
    sim = mon.sim()
    start = diag_float(sim, "encounter_start_s")
    if mon.flight is None or start is None:
        return {"path": None, "samples": 0, "error": "the encounter never started"}
    log = build_flight_log(
        mon.flight,
        encounter_start_s=start,
        dt=dt,
        duration_s=cfg.fly_s,
        k_d_stamp_s=mon.reference_stamp,
        k_s_stamp_s=k_s_stamp_of(mon, dt),
        min_range_m=diag_float(sim, "min_range_m"),
        t_min_range_s=diag_float(sim, "t_min_range_s"),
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

"""Graph benchmark: the 40 Hz loop of the full six-process graph at real time (rate 1).

``python -m spiral_avoid.bench.graph [--quick] [--duration S] [--rate R] [--seed N] [--json]``

Brings the graph up with :mod:`spiral_avoid.launch` and flies ``--duration`` s of sim time (default
300 s, ``--quick`` 20 s) of a collision encounter whose stopping criterion does not fire in-process
(seed 5), so the VPC runs for most of the run. Measured over the running phase only:

* **Control-period jitter**: ``|actual interval - T_s|`` between consecutive 40 Hz outputs (stamps one
  control period apart), from their arrival (wall clock) at a probe node in the benchmark process:
  ``/vpc/output`` (VPC timer), ``/setpoint/active`` (supervisor timer); and ``/clock`` itself (the
  simulator's pacing, which every sim-time timer inherits). p50 / p99 / max, ms.
* **Tick delay after /clock**: arrival of a 40 Hz output minus the arrival of the ``/clock`` message
  of the same instant at the same probe; this removes the sim's pacing and the probe's own stalls
  from the jitter above and shows how late each node's timer runs.
* **Missed ticks**: control instants in the sim-time span of a stream with no output stamped at them
  (``/setpoint/active`` over the whole run, ``/vpc/output`` between its first and last stamp), and
  the simulator's re-phased steps (``overruns``).
* **VPC tick -> SET_ATTITUDE_TARGET on the wire**: a UDP tap sits on the offboard link (the sim
  sends to the tap, the tap forwards to the bridge and back, so the bridge talks to the tap as if it
  were the autopilot) and timestamps every SET_ATTITUDE_TARGET the bridge sends. Each
  ``/vpc/output`` is matched to the first datagram after it, within 4 control periods, carrying
  its ``u*`` (thrust as the float32 ``F / 13 N``, yaw rate); latency = wire time - the output's
  arrival at the probe (its publish time plus one DDS hop, ~0.5 ms). Outputs the supervisor did
  not forward (stale, clamped, superseded) are counted as unmatched. ``/setpoint/active`` -> wire
  is reported the same way. The supervisor's timer fires on the same ``/clock`` as the VPC's and,
  while avoiding, waits for this period's VPC output (up to ``vpc_output_wait_s``), so it normally
  forwards it within a few ms; one whose wait expired goes out with the previous one's (one control
  period more).
* **CPU per node**: ``(utime + stime)`` from ``/proc/<pid>/stat`` over the running phase, in % of
  one core (psutil is not available); also the benchmark process itself (monitor + tap).

Prints a table; ``--json`` adds one JSON object as the last line. Exit status: that of the launch.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import select
import socket
import statistics
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from spiral_avoid.core.params import load_params
from spiral_avoid.launch import Graph, GraphConfig, Monitor, free_udp_port, run_graph
from spiral_avoid.mavlink.codec import DatagramDecoder
from spiral_avoid.sim.encounters import EncounterConfig, generate_encounter

DEFAULT_DURATION_S = 300.0
QUICK_DURATION_S = 20.0
DEFAULT_SEED = 5
FULL_SCALE_N = 13.0
MATCH_WINDOW_PERIODS = 4
"""A VPC output / setpoint not on the wire within this many control periods counts as unmatched."""


# --- the offboard-link tap --------------------------------------------------------------------------


class MavlinkTap:
    """UDP relay between the simulator (autopilot) and the bridge that timestamps setpoints on the wire.

    The sim sends to :attr:`port`; datagrams from the sim go to the bridge's ``bridge_port`` and
    datagrams from the bridge go back to wherever the sim sent from. Every SET_ATTITUDE_TARGET from
    the bridge is recorded as ``(time.monotonic(), normalised thrust, yaw rate)``.
    """

    def __init__(self, bridge_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.bridge = ("127.0.0.1", int(bridge_port))
        self.sim: tuple[str, int] | None = None
        self.setpoints: list[tuple[float, float, float]] = []
        self.forwarded = 0
        self._decoder = DatagramDecoder()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-tap", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.sock], [], [], 0.1)
            if not ready:
                continue
            try:
                data, addr = self.sock.recvfrom(65535)
            except OSError:
                continue
            t = time.monotonic()
            src = (str(addr[0]), int(addr[1]))
            if src == self.bridge:
                if self.sim is not None:
                    self.sock.sendto(data, self.sim)
                for msg in self._decoder.decode(data):
                    if msg.get_type() == "SET_ATTITUDE_TARGET":
                        self.setpoints.append((t, float(msg.thrust), float(msg.body_yaw_rate)))
            else:
                self.sim = src
                self.sock.sendto(data, self.bridge)
            self.forwarded += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.sock.close()


# --- the probe ----------------------------------------------------------------------------------------


class BenchMonitor(Monitor):
    """The launcher's monitor plus the benchmark's probes (arrival times on the monotonic clock)."""

    def __init__(self) -> None:
        super().__init__(node_name="spiral_avoid_bench_probe")
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64

        from spiral_avoid.nodes import topics

        self.vpc: list[tuple[float, float, float, float]] = []
        """(arrival, stamp, thrust N, yaw rate)"""
        self.setpoints: list[tuple[float, float, float, float]] = []
        self.clock: list[tuple[float, float]] = []
        self.solve_times: list[float] = []

        def stamp(msg: Any) -> float:
            return float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)

        def on_vpc(m: Any) -> None:
            self.vpc.append((time.monotonic(), stamp(m), float(m.position[0]), float(m.position[1])))

        def on_setpoint(m: Any) -> None:
            self.setpoints.append((time.monotonic(), stamp(m), float(m.position[0]), float(m.position[1])))

        def on_clock(m: Any) -> None:
            self.clock.append((time.monotonic(), float(m.clock.sec) + 1e-9 * float(m.clock.nanosec)))

        def on_solve(m: Any) -> None:
            self.solve_times.append(float(m.data))

        for msg_type, topic, cb in (
            (JointState, topics.VPC_OUTPUT, on_vpc),
            (JointState, topics.SETPOINT, on_setpoint),
            (Clock, topics.CLOCK, on_clock),
            (Float64, topics.VPC_SOLVE_TIME, on_solve),
        ):
            self.node.create_subscription(msg_type, topic.name, cb, topics.qos_for(topic))


# --- CPU ----------------------------------------------------------------------------------------------


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of ``pid`` (s) from /proc/<pid>/stat, or None when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class CpuSampler:
    """CPU time of each node at the encounter start and at its end."""

    start: dict[str, float] = field(default_factory=dict)
    end: dict[str, float] = field(default_factory=dict)
    t_start: float | None = None
    t_end: float | None = None

    def hook(self, mon: Monitor, graph: Graph) -> None:
        phase = mon.sim().get("phase", "")
        pids = {**graph.pids(), "bench (monitor + tap)": os.getpid()}
        if self.t_start is None and phase == "running":
            self.t_start = time.monotonic()
            self.start = {n: c for n, p in pids.items() if (c := cpu_seconds(p)) is not None}
        elif self.t_start is not None and self.t_end is None and phase == "finished":
            self.t_end = time.monotonic()
            self.end = {n: c for n, p in pids.items() if (c := cpu_seconds(p)) is not None}

    def percent(self) -> dict[str, float]:
        if self.t_start is None or self.t_end is None or self.t_end <= self.t_start:
            return {}
        wall = self.t_end - self.t_start
        return {n: 100.0 * (self.end[n] - self.start[n]) / wall for n in self.start if n in self.end}


# --- statistics ---------------------------------------------------------------------------------------


def pct(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if values else math.nan


def summary_ms(values: Sequence[float]) -> dict[str, float | int]:
    """p50 / p99 / max of values given in seconds, in ms."""
    if not values:
        return {"n": 0, "p50_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    return {
        "n": len(values),
        "p50_ms": 1e3 * pct(values, 50),
        "p99_ms": 1e3 * pct(values, 99),
        "max_ms": 1e3 * max(values),
    }


def jitter(samples: Sequence[tuple[float, float]], period: float) -> tuple[list[float], int, int]:
    """(|interval - period| for consecutive instants, missed instants, received instants) of (arrival, stamp)."""
    by_k: dict[int, float] = {}
    for arrival, stamp in samples:
        by_k.setdefault(round(stamp / period), arrival)
    if not by_k:
        return [], 0, 0
    ks = sorted(by_k)
    dev = [abs((by_k[b] - by_k[a]) - period) for a, b in itertools.pairwise(ks) if b == a + 1]
    missed = (ks[-1] - ks[0] + 1) - len(ks)
    return dev, missed, len(ks)


def wire_latency(
    outputs: Sequence[tuple[float, float, float, float]], wire: Sequence[tuple[float, float, float]], window_s: float
) -> tuple[list[float], int]:
    """Latency from each output's arrival to the first SET_ATTITUDE_TARGET carrying its command.

    Only datagrams within ``window_s`` (wall) after the arrival count: saturated commands repeat, and a
    command the supervisor never forwarded must stay unmatched, not pair with a later identical one.
    """
    lat: list[float] = []
    unmatched = 0
    times = [w[0] for w in wire]
    for arrival, _stamp, thrust, yaw_rate in outputs:
        thr32 = float(np.float32(min(1.0, max(0.0, thrust / FULL_SCALE_N))))
        yaw32 = float(np.float32(yaw_rate))
        i = int(np.searchsorted(times, arrival - 0.002))  # the probe may see the output a hair after the bridge
        hit = None
        for j in range(i, len(wire)):
            tw, th, yr = wire[j]
            if tw > arrival + window_s:
                break
            if abs(th - thr32) <= 1e-7 and abs(yr - yaw32) <= 1e-9:
                hit = tw
                break
        if hit is None:
            unmatched += 1
        else:
            lat.append(max(0.0, hit - arrival))
    return lat, unmatched


def running_only(samples: Sequence[Any], start: float | None, end: float | None) -> list[Any]:
    if start is None:
        return []
    return [s for s in samples if s[1] >= start - 1e-9 and (end is None or s[1] <= end + 1e-9)]


def analyse(mon: BenchMonitor, tap: MavlinkTap, cpu: CpuSampler, period: float, rate: float) -> dict[str, Any]:
    sim = mon.sim()
    start = float(sim["encounter_start_s"]) if sim.get("encounter_start_s") else None
    end = start + float(sim.get("encounter_time_s", "nan")) if start is not None else None
    vpc = running_only(mon.vpc, start, end)
    sps = running_only(mon.setpoints, start, end)
    clk = running_only(mon.clock, start, end)
    vpc_dev, vpc_missed, vpc_n = jitter([(a, s) for a, s, *_ in vpc], period)
    sp_dev, sp_missed, sp_n = jitter([(a, s) for a, s, *_ in sps], period)
    clk_dev, _, clk_n = jitter(clk, period)
    clock_at = {round(st / period): a for a, st in clk}
    after_clock = {
        name: [a - clock_at[round(st / period)] for a, st, *_ in samples if round(st / period) in clock_at]
        for name, samples in (("vpc_output", vpc), ("setpoint_active", sps))
    }
    wire = sorted(tap.setpoints)
    window = MATCH_WINDOW_PERIODS * period / rate
    vpc_lat, vpc_unmatched = wire_latency(vpc, wire, window)
    sp_lat, sp_unmatched = wire_latency(sps, wire, window)
    return {
        "jitter": {
            "vpc_output": summary_ms(vpc_dev),
            "setpoint_active": summary_ms(sp_dev),
            "clock": summary_ms(clk_dev),
        },
        "delay_after_clock": {k: summary_ms(v) for k, v in after_clock.items()},
        "ticks": {
            "vpc_output_received": vpc_n,
            "vpc_output_missed": vpc_missed,
            "setpoint_received": sp_n,
            "setpoint_missed": sp_missed,
            "clock_received": clk_n,
            "sim_overruns": int(sim.get("overruns", "0") or 0),
            "sim_max_step_lateness_ms": float(sim.get("max_step_lateness_ms", "nan") or "nan"),
            "sim_achieved_real_time_factor": float(sim.get("achieved_real_time_factor", "nan") or "nan"),
        },
        "latency": {
            "vpc_output_to_wire": {**summary_ms(vpc_lat), "unmatched": vpc_unmatched},
            "setpoint_to_wire": {**summary_ms(sp_lat), "unmatched": sp_unmatched},
        },
        "vpc_solve": summary_ms(mon.solve_times),
        "cpu_percent_of_one_core": {k: round(v, 1) for k, v in cpu.percent().items()},
        "wire_setpoints": len(wire),
    }


def print_report(res: Mapping[str, Any], out: Any) -> None:
    def row(name: str, s: Mapping[str, Any]) -> str:
        return f"  {name:32s} n={s['n']:6d}  p50 {s['p50_ms']:7.3f}  p99 {s['p99_ms']:7.3f}  max {s['max_ms']:8.3f} ms"

    print(
        f"graph benchmark: {res['duration_s']:g} s of sim time at rate {res['rate']:g}, encounter "
        f"{res['encounter']} (outcome {res['outcome']}, VPC active {res['vpc_active_s']:.1f} s), "
        f"{os.cpu_count()} CPUs",
        file=out,
    )
    print("control-period jitter |interval - 25 ms| (arrival at a probe):", file=out)
    for k, name in (
        ("vpc_output", "/vpc/output (VPC timer)"),
        ("setpoint_active", "/setpoint/active (supervisor)"),
        ("clock", "/clock (sim pacing)"),
    ):
        print(row(name, res["jitter"][k]), file=out)
    print("tick delay after the /clock of the same instant (same probe):", file=out)
    for k, name in (("vpc_output", "/vpc/output"), ("setpoint_active", "/setpoint/active")):
        print(row(name, res["delay_after_clock"][k]), file=out)
    t = res["ticks"]
    print(
        f"missed ticks: /vpc/output {t['vpc_output_missed']} of {t['vpc_output_received'] + t['vpc_output_missed']}, "
        f"/setpoint/active {t['setpoint_missed']} of {t['setpoint_received'] + t['setpoint_missed']}; "
        f"sim overruns {t['sim_overruns']} (max step lateness {t['sim_max_step_lateness_ms']:.1f} ms), "
        f"achieved real-time factor {t['sim_achieved_real_time_factor']:.3f}",
        file=out,
    )
    lat = res["latency"]
    print("latency to SET_ATTITUDE_TARGET on the wire:", file=out)
    for key, name in (("vpc_output_to_wire", "/vpc/output -> wire"), ("setpoint_to_wire", "/setpoint/active -> wire")):
        print(row(name, lat[key]) + f"  unmatched {lat[key]['unmatched']}", file=out)
    print(row("VPC solve (wall, in node)", res["vpc_solve"]), file=out)
    print("CPU, % of one core over the running phase:", file=out)
    for k, v in sorted(res["cpu_percent_of_one_core"].items(), key=lambda kv: -kv[1]):
        print(f"  {k:32s} {v:6.1f} %", file=out)


def _finite_or_none(obj: Any) -> Any:
    """JSON-safe copy: NaN / inf -> None."""
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_or_none(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m spiral_avoid.bench.graph", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"{QUICK_DURATION_S:g} s of sim time (CI)")
    ap.add_argument("--duration", type=float, default=None, help=f"sim seconds (default {DEFAULT_DURATION_S:g})")
    ap.add_argument("--rate", type=float, default=1.0, help="real-time factor (default 1)")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help="collision encounter seed")
    ap.add_argument("--json", action="store_true", help="also print the results as one JSON line")
    args = ap.parse_args(argv)
    duration = args.duration if args.duration is not None else (QUICK_DURATION_S if args.quick else DEFAULT_DURATION_S)
    params = load_params()
    period = float(params["resolution_supervisor"]["control_period_s"])
    enc = generate_encounter("collision", args.seed, EncounterConfig.from_params(params["quadrotor_sim"]))
    bridge_port = free_udp_port()
    tap = MavlinkTap(bridge_port)
    cpu = CpuSampler()
    holder: dict[str, BenchMonitor] = {}

    def factory() -> BenchMonitor:
        holder["mon"] = BenchMonitor()
        return holder["mon"]

    cfg = GraphConfig(
        encounter=enc,
        rate=args.rate,
        duration_s=duration,
        offboard_port=bridge_port,
        sim_overrides={"offboard_remote_port": tap.port},
    )
    # The monitor is closed inside run_graph; analyse from the samples it gathered (plain lists).
    try:
        code, rec = run_graph(cfg, quiet=True, on_spin=cpu.hook, monitor_factory=factory)
    finally:
        tap.close()
    mon = holder["mon"]
    res = analyse(mon, tap, cpu, period, args.rate)
    vpc_stamps = [s for _, s, *_ in mon.vpc]
    res.update(
        {
            "duration_s": duration,
            "rate": args.rate,
            "encounter": f"collision/{args.seed}",
            "outcome": rec.get("outcome"),
            "status": rec.get("status"),
            "vpc_active_s": (max(vpc_stamps) - min(vpc_stamps)) if vpc_stamps else 0.0,
            "cpus": os.cpu_count(),
            "median_vpc_solve_ms": 1e3 * statistics.median(mon.solve_times) if mon.solve_times else None,
            "log_dir": rec.get("log_dir"),
        }
    )
    print_report(res, sys.stdout)
    if args.json:
        print(json.dumps(_finite_or_none(res), sort_keys=True, allow_nan=False))
    return code


if __name__ == "__main__":
    sys.exit(main())

"""Graph benchmark: the 40 Hz loop of the full six-process graph at real time (rate 1).

``python -m spiral_avoid.bench.graph [--quick] [--duration S] [--scheduling both|normal|realtime]
[--compose SPEC | --compare-compose SPEC] [--seed N] [--json]``

Brings the graph up with :mod:`spiral_avoid.launch` and flies ``--duration`` s of sim time (default
300 s, ``--quick`` 20 s) of a collision encounter whose stopping criterion does not fire (per-axis-3d seed 5),
so the VPC runs for the whole run. By default it does so twice in one invocation: with the kernel's
normal scheduling (the baseline) and with the launcher's ``--realtime`` (every node ``SCHED_FIFO``,
:mod:`spiral_avoid.nodes.realtime`), and prints both. Measured over the running phase only:

* **Control-period jitter** ``|interval - T_s / rate|`` between consecutive control instants, from
  the wall times the nodes themselves record (``timing_trace_dir``, :mod:`.loop_timing`):
  ``quadrotor_sim`` publishing ``/clock`` (the beat every sim-time timer follows), the
  ``vpc_controller`` timer callback (*the* 40 Hz control period), ``resolution_supervisor``
  publishing ``/setpoint/active`` and ``mavlink_bridge`` sending SET_ATTITUDE_TARGET; and on the
  wire itself: each SET_ATTITUDE_TARGET's kernel receive time (``SO_TIMESTAMPNS``) at a UDP tap on
  the offboard link (the sim sends to the tap, the tap relays to the bridge and back), each matched
  to the instant the bridge's trace says it sent (:func:`match_wire`). p50 / p99 / max, ms.
* **Missed ticks**: control instants of the running phase a loop did not serve (for the wire: no
  SET_ATTITUDE_TARGET of that instant), and the simulator's re-phased steps (``overruns``).
* **VPC tick -> SET_ATTITUDE_TARGET on the wire**: for every instant whose ``/vpc/output`` (seen
  by a probe node, for its content only) went out unchanged, the wire's kernel time minus the VPC
  timer callback's wall time of the same instant. Instants whose VPC command is not on the wire
  (the supervisor's wait expired, a fallback, regular control) are counted as ``not forwarded``.
  Also ``/clock`` -> VPC tick (the DDS hop and wake-up that starts each period).
* **Machine stalls**: a thread of the benchmark that only sleeps 2 ms in a loop, under
  ``SCHED_FIFO`` above every node (when permitted), records each wake-up more than 10 ms late:
  those are the machine's (hypervisor, kernel), not the graph's. Missed ticks within 150 ms after
  one are counted separately.
* **CPU per node**: ``(utime + stime)`` from ``/proc/<pid>/stat`` over the running phase, in % of
  one core; also the benchmark process itself (probe + tap + the launcher's monitor).

Composition (``spiral-avoid-launch --compose``): ``--compose SPEC`` runs every mode with that grouping;
``--compare-compose SPEC`` instead flies, with normal scheduling and in one invocation, one process per
node (``none``) and then ``SPEC``, and prints both and the ratio of the graph's total CPU (every node
process, the benchmark's own aside).

Prints a table per scheduling mode; ``--json`` adds one JSON object as the last line. Exit status:
0, or that of the first launch that failed.
"""

from __future__ import annotations

import argparse
import bisect
import csv
import itertools
import json
import math
import os
import select
import shutil
import socket
import statistics
import struct
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from spiral_avoid.bench.stall_witness import StallWitness
from spiral_avoid.core.errors import SpiralAvoidError
from spiral_avoid.core.params import load_params
from spiral_avoid.launch import DEFAULT_COMPOSE, Graph, GraphConfig, Monitor, free_udp_port, parse_compose, run_graph
from spiral_avoid.mavlink.datagram import DatagramDecoder
from spiral_avoid.mavlink.records import thrust_to_normalized
from spiral_avoid.nodes.realtime import GRAPH_PRIORITIES
from spiral_avoid.sim.encounters import EncounterConfig, generate_encounter

DEFAULT_DURATION_S = 300.0
QUICK_DURATION_S = 20.0
DEFAULT_SEED = 5
BENCH_ENCOUNTER_MODEL = "per-axis-3d"
LOOP_NODES = (
    ("quadrotor_sim", "/clock published"),
    ("vpc_controller", "VPC timer callback"),
    ("resolution_supervisor", "/setpoint/active published"),
    ("mavlink_bridge", "SET_ATTITUDE_TARGET sent"),
)
"""Nodes that time their own 40 Hz loop, and what each one times."""
BENCH_PROCESS = "bench (monitor + tap)"
"""CPU key of the benchmark's own process (not part of the graph's total)."""
WIRE = "wire"
"""Key of the SET_ATTITUDE_TARGET kernel receive times among the loops."""


# --- the offboard-link tap --------------------------------------------------------------------------

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
"""Linux: the kernel stamps each received datagram (CLOCK_REALTIME, ns) in an ancillary message."""
_TIMESPEC = struct.Struct("@ll")


def realtime_to_monotonic_offset(samples: int = 20) -> float:
    """``CLOCK_REALTIME - CLOCK_MONOTONIC`` (s) from the tightest of ``samples`` bracketed reads."""
    best = (math.inf, 0.0)
    for _ in range(samples):
        a = time.monotonic()
        r = time.time()
        b = time.monotonic()
        best = min(best, (b - a, r - 0.5 * (a + b)))
    return best[1]


def kernel_rx_time(ancdata: Sequence[tuple[int, int, bytes]], offset_s: float | None = None) -> float:
    """A datagram's kernel receive time on the ``time.monotonic()`` clock (s); now if the kernel gave none.

    The kernel's stamp (``CLOCK_REALTIME``) is taken when the datagram reaches the socket, so it does
    not include the reading thread's own scheduling; ``offset_s`` is
    :func:`realtime_to_monotonic_offset` (measured now when not given). Linux turns receive stamping
    on asynchronously after the first ``SO_TIMESTAMPNS``; datagrams read before that are stamped at
    the read (the tap enables it seconds before the graph sends anything).
    """
    for level, kind, payload in ancdata:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(payload)
            off = realtime_to_monotonic_offset() if offset_s is None else offset_s
            return float(sec) + 1e-9 * float(nsec) - off
    return time.monotonic()


class MavlinkTap:
    """UDP relay between the simulator (autopilot) and the bridge that timestamps setpoints on the wire.

    The sim sends to :attr:`port`; datagrams from the sim go to the bridge's ``bridge_port`` and
    datagrams from the bridge go back to wherever the sim sent from. Every SET_ATTITUDE_TARGET from
    the bridge is recorded as ``(kernel receive time on the monotonic clock, normalised thrust, yaw
    rate)``. The tap is a hop of the offboard link (telemetry to the bridge, setpoints back to the
    sim; setpoints are stamped on arrival, before the tap relays them): with ``realtime_priority``
    its thread runs under ``SCHED_FIFO`` like the nodes, when permitted.
    """

    def __init__(self, bridge_port: int, *, realtime_priority: int = 0, name: str = "mavlink-tap") -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.setblocking(False)
        self.bridge = ("127.0.0.1", int(bridge_port))
        self.sim: tuple[str, int] | None = None
        self.setpoints: list[tuple[float, float, float]] = []
        self.forwarded = 0
        self.realtime_priority = int(realtime_priority)
        self.scheduling = "normal scheduling"
        self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self._offset = realtime_to_monotonic_offset()
        self._decoder = DatagramDecoder()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def on_bridge_message(self, t: float, msg: Any) -> None:
        """One decoded message from the bridge, received at ``t`` (kernel stamp, monotonic s)."""
        if msg.get_type() == "SET_ATTITUDE_TARGET":
            self.setpoints.append((t, float(msg.thrust), float(msg.body_yaw_rate)))

    def _run(self) -> None:
        if self.realtime_priority:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime_priority))
                self.scheduling = f"SCHED_FIFO priority {self.realtime_priority}"
            except OSError as exc:
                self.scheduling = f"normal scheduling (SCHED_FIFO refused: {exc})"
        while not self._stop.is_set():
            if not select.select([self.sock], [], [], 0.1)[0]:
                continue
            while True:  # drain: a flood must not queue the bridge's datagrams behind it
                try:
                    data, ancdata, _flags, addr = self.sock.recvmsg(65535, socket.CMSG_SPACE(_TIMESPEC.size))
                except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                    break
                except OSError:
                    return
                t = kernel_rx_time(ancdata, self._offset)
                src = (str(addr[0]), int(addr[1]))
                if src == self.bridge:
                    if self.sim is not None:
                        self.sock.sendto(data, self.sim)
                    for msg in self._decoder.decode(data):
                        self.on_bridge_message(t, msg)
                else:
                    self.sim = src
                    self.sock.sendto(data, self.bridge)
                self.forwarded += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()


# --- the probe ----------------------------------------------------------------------------------------


class BenchMonitor(Monitor):
    """The launcher's monitor plus a probe of the VPC's output content and solve times (no timing)."""

    def __init__(self, period_s: float) -> None:
        super().__init__(node_name="spiral_avoid_bench_probe")
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64

        from spiral_avoid.nodes import topics

        self.vpc: dict[int, tuple[float, float, bool]] = {}
        """instant index -> (thrust N, yaw rate rad/s, is a fallback)"""
        self.solve_times: list[float] = []

        def on_vpc(m: Any) -> None:
            stamp = float(m.header.stamp.sec) + 1e-9 * float(m.header.stamp.nanosec)
            self.vpc[round(stamp / period_s)] = (float(m.position[0]), float(m.position[1]), m.header.frame_id != "")

        def on_solve(m: Any) -> None:
            self.solve_times.append(float(m.data))


        self.node.create_subscription(JointState, topics.VPC_OUTPUT.name, on_vpc,
                                      topics.stream_qos(topics.VPC_OUTPUT, depth=200))
        self.node.create_subscription(Float64, topics.VPC_SOLVE_TIME.name, on_solve,
                                      topics.stream_qos(topics.VPC_SOLVE_TIME, depth=200))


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
        pids = {**graph.process_pids(), BENCH_PROCESS: os.getpid()}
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


# --- analysis ----------------------------------------------------------------------------------------


def pct(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else math.nan


def summary_ms(values: Sequence[float]) -> dict[str, float | int]:
    """n and p50 / p99 / max of values given in seconds, in ms."""
    if not len(values):
        return {"n": 0, "p50_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    return {
        "n": len(values),
        "p50_ms": 1e3 * pct(values, 50),
        "p99_ms": 1e3 * pct(values, 99),
        "max_ms": 1e3 * float(max(values)),
    }


def read_trace(path: Path, period_s: float) -> dict[int, float]:
    """A node's loop trace (``instant_s,wall_s`` CSV) as instant index -> wall time of its first serving."""
    out: dict[int, float] = {}
    try:
        text = path.read_text(encoding="utf-8")
    except OSError:
        return out
    if not text.endswith("\n"):  # the last line was cut short (the node stopped mid-write): drop it
        text = text[: text.rfind("\n") + 1]
    for row in csv.DictReader(text.splitlines()):
        try:
            k = round(float(row["instant_s"]) / period_s)
            out.setdefault(k, float(row["wall_s"]))
        except (KeyError, TypeError, ValueError):
            continue
    return out


def period_jitter(
    times: Mapping[int, float], k0: int, k1: int, wall_period_s: float
) -> tuple[list[float], int]:
    """(|interval - wall period| of consecutive instants, instants missed) over instants ``k0..k1``."""
    ks = [k for k in range(k0, k1 + 1) if k in times]
    dev = [abs(times[b] - times[a] - wall_period_s) for a, b in itertools.pairwise(ks) if b == a + 1]
    return dev, (k1 - k0 + 1) - len(ks)


def on_wire(thrust_n: float, yaw_rate: float) -> tuple[float, float]:
    """A command as SET_ATTITUDE_TARGET carries it from a bridge with the default full scale (float32s)."""
    return float(np.float32(thrust_to_normalized(thrust_n))), float(np.float32(yaw_rate))


def same_on_wire(a: tuple[float, float], b: tuple[float, float]) -> bool:
    return abs(a[0] - b[0]) <= 1e-7 and abs(a[1] - b[1]) <= 1e-9


WIRE_MATCH_S = 0.01
"""A datagram belongs to the bridge's send of an instant if the tap received it within this long before
the bridge recorded the send (the bridge records after ``sendto`` returns)."""


def match_wire(
    sent: Mapping[int, float], wire: Sequence[tuple[float, float, float]]
) -> dict[int, tuple[float, float, float]]:
    """The SET_ATTITUDE_TARGET of each instant the bridge forwarded: instant -> (kernel time, thrust, yaw rate).

    ``sent`` is the bridge's own trace (instant -> wall time it recorded the send, after ``sendto``
    returned); ``wire`` the tap's ``(kernel time, thrust, yaw rate)``. Each instant takes the last
    datagram the tap received in ``[sent - WIRE_MATCH_S, sent]``, so the bridge's gap fills and its
    stream before forwarding (not new instants in its trace, and at least 1.5 periods after the send
    they repeat) are never taken for a setpoint, and an instant whose datagram never arrived stays
    unmatched (missed on the wire), as does one whose bridge was descheduled for longer than the
    window between ``sendto`` and its record.
    """
    times = [w[0] for w in wire]
    out: dict[int, tuple[float, float, float]] = {}
    for k, w in sent.items():
        i = bisect.bisect_right(times, w + 1e-4) - 1  # 0.1 ms for the two clocks' reads
        if i >= 0 and times[i] >= w - WIRE_MATCH_S:
            out[k] = wire[i]
    return out


def forwarded_unchanged(vpc: tuple[float, float, bool], setpoint: tuple[float, float] | None) -> bool:
    """True when the setpoint of the VPC output's instant (as the wire carried it) is the VPC's command."""
    thrust, yaw_rate, fallback = vpc
    if setpoint is None or fallback:
        return False
    return same_on_wire(on_wire(thrust, yaw_rate), setpoint)


STALL_WINDOW_S = 0.15
"""A missed instant within this long after a machine stall is put down to the stall."""


def missed_instants(times: Mapping[int, float], k0: int, k1: int) -> list[int]:
    return [k for k in range(k0, k1 + 1) if k not in times]


def analyse(
    mon: BenchMonitor,
    tap: MavlinkTap,
    cpu: CpuSampler,
    trace_dir: Path,
    period: float,
    rate: float,
    witness: StallWitness | None = None,
) -> dict[str, Any]:
    """Every measure of one run (see the module docstring), from the traces, the tap and the probe."""
    sim = mon.sim()
    start = float(sim["encounter_start_s"]) if sim.get("encounter_start_s") else math.nan
    enc_time = float(sim.get("encounter_time_s", "nan") or "nan")
    loops = {name: read_trace(trace_dir / f"{name}.csv", period) for name, _ in LOOP_NODES}
    on_the_wire = match_wire(loops["mavlink_bridge"], sorted(tap.setpoints))
    wire = {k: v[0] for k, v in on_the_wire.items()}
    loops[WIRE] = wire
    res: dict[str, Any] = {"jitter": {}, "missed": {}}
    if not (math.isfinite(start) and math.isfinite(enc_time)):
        return res
    # The instants whose commands fly in the encounter: t_k0 = its start .. the one before its end.
    k0, k1 = round(start / period), round((start + enc_time) / period) - 1
    vpc_t, clk_t = loops["vpc_controller"], loops["quadrotor_sim"]
    res["missed_near_stall"] = {}
    for name, times in loops.items():
        dev, missed = period_jitter(times, k0, k1, period / rate)
        res["jitter"][name] = summary_ms(dev)
        res["missed"][name] = missed
        if witness is not None and k0 in clk_t:
            def wall_of(k: int) -> float:  # when instant k was due: its /clock, or the schedule from k0's
                return clk_t.get(k, clk_t[k0] + (k - k0) * period / rate)

            res["missed_near_stall"][name] = sum(
                1 for k in missed_instants(times, k0, k1) if witness.near(wall_of(k), STALL_WINDOW_S)
            )
    if witness is not None and k0 in clk_t:
        w0, w1 = clk_t[k0], clk_t.get(k1, math.inf)
        stalls = [late for t, late in witness.stalls if w0 <= t <= w1]
        res["machine_stalls"] = {**summary_ms(stalls), "threshold_ms": 1e3 * witness.threshold_s,
                                 "witness_above_the_graph": witness.above_the_graph}
    latency: list[float] = []
    not_forwarded = negative = 0
    for k, out in mon.vpc.items():
        if not (k0 <= k <= k1) or k not in vpc_t:
            continue
        carried = on_the_wire.get(k)
        if carried is not None and forwarded_unchanged(out, (carried[1], carried[2])):
            lat = wire[k] - vpc_t[k]
            if lat < 0.0:  # on the wire before its tick: a mismatch, not a latency
                negative += 1
            else:
                latency.append(lat)
        else:
            not_forwarded += 1
    res["vpc_tick_to_wire"] = {**summary_ms(latency), "not_forwarded": not_forwarded, "negative": negative}
    res["clock_to_vpc_tick"] = summary_ms([vpc_t[k] - clk_t[k] for k in range(k0, k1 + 1) if k in vpc_t and k in clk_t])
    res["instants"] = k1 - k0 + 1
    res["sim"] = {
        "overruns": int(sim.get("overruns", "0") or 0),
        "max_step_lateness_ms": float(sim.get("max_step_lateness_ms", "nan") or "nan"),
        "achieved_real_time_factor": float(sim.get("achieved_real_time_factor", "nan") or "nan"),
    }
    res["scheduling"] = {n: mon.diagnostics.get(n, {}).get("scheduling", "?") for n, _ in LOOP_NODES}
    res["scheduling"]["tap"] = tap.scheduling
    res["vpc_solve"] = summary_ms(mon.solve_times)
    res["vpc_outputs"] = sum(1 for k in mon.vpc if k0 <= k <= k1)
    res["cpu_percent_of_one_core"] = {k: round(v, 1) for k, v in cpu.percent().items()}
    res["graph_cpu_percent_of_one_core"] = round(sum(v for k, v in cpu.percent().items() if k != BENCH_PROCESS), 1)
    return res


def print_report(res: Mapping[str, Any], out: Any) -> None:
    def row(name: str, s: Mapping[str, Any], extra: str = "") -> str:
        return (f"  {name:40s} n={s['n']:6d}  p50 {s['p50_ms']:7.3f}  p99 {s['p99_ms']:7.3f}  "
                f"max {s['max_ms']:8.3f} ms{extra}")

    print(
        f"[{res['mode']}, compose {res.get('compose', 'none')}"
        f"{'' if res.get('compose', 'none') == 'none' else ' (' + str(res.get('compose_executor')) + ' executor)'}] "
        f"{res['duration_s']:g} s of sim time at rate "
        f"{res['rate']:g}, encounter "
        f"{res['encounter']} (outcome {res['outcome']}, {res.get('vpc_outputs', 0)} VPC outputs), "
        f"{os.cpu_count()} CPUs, load before {res['load_before']:.2f}",
        file=out,
    )
    if res.get("status") != "finished":
        print(f"  WARNING: the run did not finish ({res.get('status')}): the numbers below cover part of it",
              file=out)
    if "instants" not in res:
        print("  no running phase: nothing measured (see the launch logs)", file=out)
        return
    print(f"  control-period jitter |interval - {1e3 * res['period_s'] / res['rate']:g} ms| over "
          f"{res['instants']} instants:", file=out)
    names = dict(LOOP_NODES)
    names[WIRE] = "SET_ATTITUDE_TARGET on the wire"
    for key, what in names.items():
        label = f"{key}: {what}" if key != WIRE else f"tap: {what} (kernel rx)"
        print(row(label, res["jitter"][key], f"  missed {res['missed'][key]}"), file=out)
    ms_ = res.get("machine_stalls")
    if ms_ is not None:
        near = res.get("missed_near_stall", {})
        who = "above every node" if ms_["witness_above_the_graph"] else "at normal priority"
        print(f"  machine stalls (sleep loops, one per CPU, {who}, woke > {ms_['threshold_ms']:g} ms late): "
              f"{ms_['n']}, "
              f"max {ms_['max_ms']:.1f} ms; missed ticks within {1e3 * STALL_WINDOW_S:g} ms after one: "
              + ", ".join(f"{k} {v}" for k, v in near.items()), file=out)
    sim = res["sim"]
    print(f"  sim overruns {sim['overruns']} (max step lateness {sim['max_step_lateness_ms']:.1f} ms), "
          f"achieved real-time factor {sim['achieved_real_time_factor']:.3f}", file=out)
    lat = res["vpc_tick_to_wire"]
    print(row("VPC tick -> SET_ATTITUDE_TARGET on the wire", lat,
              f"  not forwarded {lat['not_forwarded']}, negative {lat['negative']}"), file=out)
    print(row("/clock published -> VPC tick", res["clock_to_vpc_tick"]), file=out)
    print(row("VPC solve (wall, in node)", res["vpc_solve"]), file=out)
    cpu = ", ".join(f"{k} {v:.1f}" for k, v in sorted(res["cpu_percent_of_one_core"].items(), key=lambda kv: -kv[1]))
    print(f"  CPU, % of one core: {cpu}; the graph's total {res['graph_cpu_percent_of_one_core']:.1f}", file=out)
    sched = res["scheduling"]
    print(f"  scheduling: {sched.get('vpc_controller', '?')} (vpc_controller)", file=out)
    if res["mode"] == "realtime":
        normal = sorted(n for n, s in sched.items() if not str(s).startswith("SCHED_FIFO"))
        if normal:
            print(f"  WARNING: not under SCHED_FIFO: {', '.join(f'{n} ({sched[n]})' for n in normal)}", file=out)


def finite_or_none(obj: Any) -> Any:
    """JSON-safe copy: NaN / inf -> None."""
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def bench_once(
    realtime: bool, duration: float, rate: float, seed: int, *, keep_traces: bool = False, compose: str = "none",
    executor: str = "single",
) -> tuple[int, dict[str, Any]]:
    """One launch of the graph with the tap and the probe; (launch exit status, results)."""
    params = load_params()
    period = float(params["resolution_supervisor"]["control_period_s"])
    # the stress-3d model's seed 5 never stops avoiding, so the VPC runs the whole benchmark
    enc_cfg = replace(EncounterConfig.from_params(params["quadrotor_sim"]), model=BENCH_ENCOUNTER_MODEL)
    enc = generate_encounter("collision", seed, enc_cfg)
    bridge_port = free_udp_port()
    tap = MavlinkTap(bridge_port, realtime_priority=GRAPH_PRIORITIES["mavlink_bridge"] if realtime else 0)
    # in both modes: a witness of the machine, not of the graph (it costs ~1 % of a core)
    witness = StallWitness(realtime_priority=max(GRAPH_PRIORITIES.values()) + 10)
    cpu = CpuSampler()
    holder: dict[str, BenchMonitor] = {}
    trace_dir = Path(tempfile.mkdtemp(prefix="spiral_avoid_bench_trace_"))
    load_before = os.getloadavg()[0]

    def factory() -> BenchMonitor:
        holder["mon"] = BenchMonitor(period)
        return holder["mon"]

    cfg = GraphConfig(
        encounter=enc,
        rate=rate,
        duration_s=duration,
        offboard_port=bridge_port,
        sim_overrides={"offboard_remote_port": tap.port},
        node_overrides={name: {"timing_trace_dir": str(trace_dir)} for name, _ in LOOP_NODES},
        realtime=realtime,
        compose=parse_compose(compose),
        compose_executor=executor,
    )
    try:
        code, rec = run_graph(cfg, quiet=True, on_spin=cpu.hook, monitor_factory=factory)
    finally:
        tap.close()
        witness.close()
    res = analyse(holder["mon"], tap, cpu, trace_dir, period, rate, witness)
    mon = holder["mon"]
    res.update(
        {
            "mode": "realtime" if realtime else "normal",
            "compose": compose,
            "compose_executor": executor,
            "duration_s": duration,
            "rate": rate,
            "period_s": period,
            "encounter": f"collision/{seed}",
            "outcome": rec.get("outcome"),
            "status": rec.get("status"),
            "load_before": load_before,
            "cpus": os.cpu_count(),
            "median_vpc_solve_ms": 1e3 * statistics.median(mon.solve_times) if mon.solve_times else None,
            "log_dir": rec.get("log_dir"),
            "trace_dir": str(trace_dir) if keep_traces else None,
        }
    )
    if not keep_traces:
        shutil.rmtree(trace_dir, ignore_errors=True)
    return code, res


def run_plan(scheduling: str, compose: str, compare: str | None) -> list[tuple[bool, str]]:
    """The runs of one invocation: (realtime, compose spec) each."""
    if compare is not None:
        return [(False, "none"), (False, compare)]
    modes = {"both": (False, True), "normal": (False,), "realtime": (True,)}[scheduling]
    return [(rt, compose) for rt in modes]


def print_comparison(base: Mapping[str, Any], comp: Mapping[str, Any], out: Any) -> None:
    """The issue-10 targets side by side: separate processes vs composed, normal scheduling."""
    def get(res: Mapping[str, Any], *keys: str) -> float:
        v: Any = res
        for k in keys:
            v = v.get(k, {}) if isinstance(v, Mapping) else {}
        return float(v) if isinstance(v, int | float) else math.nan

    def unexplained(res: Mapping[str, Any]) -> int:
        missed = res.get("missed", {}).get("vpc_controller", 0)
        return int(missed - res.get("missed_near_stall", {}).get("vpc_controller", 0))

    print(f"compose none vs {comp.get('compose')} (normal scheduling):", file=out)
    rows = [
        ("VPC control-period jitter p50 ms", ("jitter", "vpc_controller", "p50_ms"), "<= 1 at p99"),
        ("VPC control-period jitter p99 ms", ("jitter", "vpc_controller", "p99_ms"), "<= 1"),
        ("wire jitter p99 ms", ("jitter", WIRE, "p99_ms"), ""),
        ("VPC tick -> wire p50 ms", ("vpc_tick_to_wire", "p50_ms"), ""),
        ("VPC tick -> wire p99 ms", ("vpc_tick_to_wire", "p99_ms"), "<= 2"),
        ("graph CPU, % of one core", ("graph_cpu_percent_of_one_core",), "<= half of none"),
    ]
    for label, keys, target in rows:
        print(f"  {label:34s} {get(base, *keys):9.3f}  {get(comp, *keys):9.3f}   target {target}", file=out)
    for res in (base, comp):
        print(f"  missed VPC ticks [{res.get('compose')}]: {res.get('missed', {}).get('vpc_controller')} "
              f"({unexplained(res)} not explained by a machine stall); wire {res.get('missed', {}).get(WIRE)}",
              file=out)
    b, c = get(base, "graph_cpu_percent_of_one_core"), get(comp, "graph_cpu_percent_of_one_core")
    if b > 0.0:
        print(f"  graph CPU composed / separate: {c / b:.2f}", file=out)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m spiral_avoid.bench.graph", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"{QUICK_DURATION_S:g} s of sim time per mode (CI)")
    ap.add_argument("--duration", type=float, default=None, help=f"sim seconds (default {DEFAULT_DURATION_S:g})")
    ap.add_argument("--rate", type=float, default=1.0, help="real-time factor (default 1)")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help="collision encounter seed")
    ap.add_argument(
        "--scheduling",
        choices=("both", "normal", "realtime"),
        default="both",
        help="normal scheduling (the baseline), the launcher's --realtime, or both in this order (default)",
    )
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--compose", default=DEFAULT_COMPOSE, metavar="SPEC",
                       help=f"spiral-avoid-launch --compose of every run (default {DEFAULT_COMPOSE})")
    group.add_argument("--compare-compose", default=None, metavar="SPEC",
                       help="normal scheduling only: one process per node, then SPEC, in this one invocation")
    ap.add_argument("--compose-executor", choices=("single", "multi"), default="single",
                    help="executor of each composed group (spiral_avoid.nodes.container --executor; default single)")
    ap.add_argument("--json", action="store_true", help="also print the results as one JSON line")
    ap.add_argument("--keep-traces", action="store_true", help="keep the nodes' loop traces (path in the JSON)")
    args = ap.parse_args(argv)
    duration = args.duration if args.duration is not None else (QUICK_DURATION_S if args.quick else DEFAULT_DURATION_S)
    if not (duration > 0.0 and args.rate > 0.0):
        print("bench.graph: --duration and --rate must be > 0", file=sys.stderr)
        return 2
    try:
        for spec in (args.compose, args.compare_compose):
            if spec is not None:
                parse_compose(spec)
    except SpiralAvoidError as exc:
        print(f"bench.graph: {exc}", file=sys.stderr)
        return 2
    runs = run_plan(args.scheduling, args.compose, args.compare_compose)
    results: list[dict[str, Any]] = []
    status = 0
    for realtime, compose in runs:
        code, res = bench_once(realtime, duration, args.rate, args.seed, keep_traces=args.keep_traces, compose=compose,
                               executor=args.compose_executor)
        print_report(res, sys.stdout)
        sys.stdout.flush()
        results.append(res)
        status = status or code
        if code in (130, 143):  # interrupted (SIGINT / SIGTERM): no further runs
            break
    if args.compare_compose is not None and len(results) == 2:
        print_comparison(results[0], results[1], sys.stdout)
    if args.json:
        print(json.dumps(finite_or_none({"runs": results}), sort_keys=True, allow_nan=False))
    return status


if __name__ == "__main__":
    sys.exit(main())

"""MAVLink fuzz against a flying graph: does anyone but the project's own bridge and ground station fly it?

``python -m spiral_avoid.bench.mavlink_fuzz [--quick] [--frames N] [--rate HZ] [--no-bridge] [--seed N] [--json]``

Brings the whole graph up with :mod:`spiral_avoid.launch` (rate 1, collision encounter seed 150)
with a UDP relay on the offboard link (the sim sends to the relay, the relay to the bridge and back;
it counts the bridge's setpoints and commands on the wire) and a ground station (255/190) that
latches the simulator's GCS link and records its telemetry. Three seconds into the encounter it
sends ``--frames`` MAVLink frames (default 30,000; ``--quick`` 3,000) at ``--rate`` datagrams a
second (default 2,000; ``--quick`` 1,000, so that its fuzz lasts three seconds) made by
:class:`~spiral_avoid.mavlink.testing.MavlinkFuzzer`: garbage, oversize, empty, truncated,
wrong-CRC, bad-header, MAVLink 1, foreign-id commands and setpoints (disarm, forced disarm, HOLD /
POSCTL, thrust 0, yaw 3.4e38), extreme values and multi-frame datagrams, at every MAVLink port of
the graph:

* the simulator's offboard port, from fresh sockets, half of them with the bridge's or the ground
  station's own ids (the link is latched to the relay, so they must be dropped for their address);
* the simulator's GCS port, half from fresh sockets (as above), half over the latched ground
  station's own socket with foreign ids (they must be refused for their ids);
* the bridge's port (unless ``--no-bridge``), from fresh sockets: HEARTBEAT / ATTITUDE /
  LOCAL_POSITION_NED forged as the autopilot (1/1: disarmed, HOLD, extreme values) and fuzz.

Prints, for the fuzz window:

* **crashes**: nodes that died or hung (the launcher's outcome) and the graph's status;
* **frames acted on**: setpoints and commands the simulator accepted beyond what the bridge sent
  (its ``accepted_gcs``, and ``accepted_offboard`` above the relay's count), mode or arming changes
  the ground station saw, and datagrams the graph sent to an attacker's socket (a redirected link:
  telemetry from the sim, setpoints from the bridge);
* **setpoint rate**: the bridge's SET_ATTITUDE_TARGET on the wire (at the relay), min per full
  second of sim time by the setpoints' own stamps (``time_boot_ms``, the bridge's control instant;
  the target is >= 39/s at 40 Hz), and per full wall second of the fuzz and of the three seconds
  before it (the baseline): the graph runs on sim time, so a machine that runs it below real time
  (the simulator's achieved real-time factor is printed too) lowers the wall rate, not the first;
* **altitude lost**: the altitude at the fuzz start minus the lowest during it and one second after
  (LOCAL_POSITION_NED on the ground station's link).

Exit status 0 when there were no crashes, nothing was acted on and the rate held (>= 39/s); 1
otherwise; 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import json
import math
import select
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spiral_avoid.bench.graph import MavlinkTap, finite_or_none
from spiral_avoid.core.params import load_params
from spiral_avoid.launch import GraphConfig, free_udp_port, run_graph
from spiral_avoid.mavlink.datagram import DatagramDecoder
from spiral_avoid.mavlink.decoders import decode_heartbeat
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.testing import MavlinkFuzzer
from spiral_avoid.sim.encounters import EncounterConfig, generate_encounter

DEFAULT_FRAMES = 30_000
QUICK_FRAMES = 3_000
DEFAULT_RATE_HZ = 2_000.0
QUICK_RATE_HZ = 1_000.0
ENCOUNTER = ("collision", 150)
"""t_cpa 10.1 s, r0 1.0 m (the graph test's encounter): avoidance runs through the fuzz."""
FUZZ_START_S = 3.0
"""Wall seconds into the encounter (phase ``running``) before the fuzz starts: the rate's baseline."""
MIN_RATE_PER_S = 39
GCS_IDS = (255, 190)
AUTOPILOT_IDS = (1, 1)
Address = tuple[str, int]


def _udp(port: int = 0) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.setblocking(False)
    return sock


class Relay(MavlinkTap):
    """UDP hop on the offboard link (:class:`spiral_avoid.bench.graph.MavlinkTap`): sim -> bridge and
    back; counts the bridge's setpoints (timed by the kernel's receive stamp, so a late relay thread
    does not bend the rate) and commands."""

    def __init__(self, bridge_port: int) -> None:
        self.setpoint_t: list[float] = []
        self.setpoint_sim_ms: list[int] = []
        """``time_boot_ms`` of each setpoint: the bridge's sim-time stamp (its control instant)."""
        self.commands = 0
        super().__init__(bridge_port, name="fuzz-relay")

    def on_bridge_message(self, t: float, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "SET_ATTITUDE_TARGET":
            self.setpoint_t.append(t)
            self.setpoint_sim_ms.append(int(msg.time_boot_ms))
        elif kind in ("COMMAND_LONG", "SET_MODE"):
            self.commands += 1


class GroundStation:
    """A ground station (255/190) on the simulator's GCS link: heartbeats, records mode and altitude."""

    def __init__(self) -> None:
        self.sock = _udp()
        self.sim_port: int | None = None
        self.enc = MavlinkEncoder(*GCS_IDS)
        self.altitude: list[tuple[float, float]] = []
        """(wall s, altitude m = -z of LOCAL_POSITION_NED)."""
        self.states: list[tuple[float, str | None, bool]] = []
        """(wall s, mode, armed) of each HEARTBEAT."""
        self._decoder = DatagramDecoder()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fuzz-gcs", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.sim_port is not None and now >= next_hb:
                hb = self.enc.heartbeat(mav_type=6, autopilot=8, base_mode=0, custom_mode=0, system_status=4)
                self.sock.sendto(hb, ("127.0.0.1", self.sim_port))
                next_hb = now + 1.0
            if not select.select([self.sock], [], [], 0.1)[0]:
                continue
            while True:
                try:
                    data, _ = self.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                    break
                except OSError:
                    return
                t = time.monotonic()
                for msg in self._decoder.decode(data):
                    kind = msg.get_type()
                    if kind == "LOCAL_POSITION_NED":
                        self.altitude.append((t, -float(msg.z)))
                    elif kind == "HEARTBEAT":
                        hb_ = decode_heartbeat(msg)
                        mode = getattr(hb_, "mode", None)
                        self.states.append((t, mode, bool(getattr(hb_, "armed", False))))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()


def forged_autopilot(rng: np.random.Generator, enc: MavlinkEncoder) -> bytes:
    """A frame an attacker forges as the autopilot (1/1) for the bridge: HEARTBEAT, ATTITUDE or LOCAL_POSITION_NED."""
    extreme = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e6, 0.0)
    choice = int(rng.integers(3))
    if choice == 0:
        mode = ("HOLD", "POSCTL", "OFFBOARD")[int(rng.integers(3))]
        return enc.autopilot_heartbeat(armed=bool(rng.random() < 0.5), mode=mode, system_status=4)
    vals = [float(extreme[int(rng.integers(len(extreme)))]) for _ in range(6)]
    t_ms = int(rng.integers(0, 2**32))
    return enc.attitude(t_ms, *vals) if choice == 1 else enc.local_position_ned(t_ms, *vals)


@dataclass
class Plan:
    """The datagrams to send: ``(socket index, bytes, port name)``; socket 0 is the ground station's."""

    items: list[tuple[int, bytes, str]] = field(default_factory=list)
    frames: int = 0
    per_port: dict[str, int] = field(default_factory=dict)


def make_plan(frames: int, seed: int, *, bridge: bool, attackers: int) -> Plan:
    """At least ``frames`` frames spread over the ports (see the module docstring); deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    spoof = MavlinkFuzzer(rng, spoof_allowed=True)
    foreign = MavlinkFuzzer(rng)
    at_bridge = MavlinkFuzzer(rng, allowed=(AUTOPILOT_IDS,), spoof_allowed=True)
    forger = MavlinkEncoder(*AUTOPILOT_IDS)
    ports = ("offboard", "gcs", "bridge") if bridge else ("offboard", "gcs")
    plan = Plan(per_port={p: 0 for p in ports})
    i = 0
    while plan.frames < frames:
        port = ports[i % len(ports)]
        attacker = 1 + int(rng.integers(attackers))
        if port == "offboard":
            d = spoof.datagram()
            item, n = (attacker, d.data, port), d.frames
        elif port == "gcs":
            fresh = bool(rng.random() < 0.5)  # else over the latched ground station's socket, foreign ids only
            d = spoof.datagram() if fresh else foreign.datagram()
            item, n = (attacker if fresh else 0, d.data, port), d.frames
        elif rng.random() < 0.6:
            item, n = (attacker, forged_autopilot(rng, forger), port), 1
        else:
            d = at_bridge.datagram()
            item, n = (attacker, d.data, port), d.frames
        plan.items.append(item)
        plan.frames += n
        plan.per_port[port] += n
        i += 1
    return plan


class Fuzz:
    """Sends a :class:`Plan` at ``rate_hz`` datagrams a second from a thread, once :meth:`start` is called."""

    def __init__(self, plan: Plan, gcs: GroundStation, ports: dict[str, int], rate_hz: float, attackers: int) -> None:
        self.plan = plan
        self.socks = [gcs.sock, *(_udp() for _ in range(attackers))]
        self.ports = ports
        self.rate_hz = rate_hz
        self.t0: float | None = None
        self.t1: float | None = None
        self.replies = 0
        """Datagrams that reached an attacker socket (socket 0, the ground station, excluded)."""
        self.reply_kinds: dict[str, int] = {}
        self.errors = 0
        self._decoder = DatagramDecoder()
        self._thread = threading.Thread(target=self._run, name="fuzzer", daemon=True)

    def start(self) -> None:
        self._thread.start()

    @property
    def started(self) -> bool:
        return self.t0 is not None

    @property
    def done(self) -> bool:
        return self.t1 is not None

    def _drain_attackers(self) -> None:
        for sock in self.socks[1:]:
            while True:
                try:
                    data, _ = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError, OSError):
                    break
                self.replies += 1
                for msg in self._decoder.decode(data):
                    self.reply_kinds[msg.get_type()] = self.reply_kinds.get(msg.get_type(), 0) + 1

    def _run(self) -> None:
        self.t0 = t0 = time.monotonic()
        batch = 10
        period = batch / self.rate_hz
        items = self.plan.items
        for j in range(0, len(items), batch):
            for sock_i, data, port in items[j : j + batch]:
                try:
                    self.socks[sock_i].sendto(data, ("127.0.0.1", self.ports[port]))
                except OSError:
                    self.errors += 1
            self._drain_attackers()
            pause = t0 + (j // batch + 1) * period - time.monotonic()
            if pause > 0:
                time.sleep(pause)
        self.t1 = time.monotonic()

    def close(self) -> None:
        self._thread.join(timeout=5.0)
        self._drain_attackers()
        for sock in self.socks[1:]:
            sock.close()


def _int(d: dict[str, str], key: str) -> int:
    try:
        return int(d.get(key, "0") or 0)
    except ValueError:
        return 0


def per_second(times: Sequence[float], t0: float, t1: float) -> list[int]:
    """Counts of ``times`` in each full second ``[t0 + k, t0 + k + 1)`` within ``[t0, t1]`` (at least one bin)."""
    n = max(1, int((t1 - t0) // 1.0))
    counts = [0] * n
    for t in times:
        k = math.floor(t - t0)
        if 0 <= k < n:
            counts[k] += 1
    return counts


def analyse(
    rec: dict[str, Any], fuzz: Fuzz, relay: Relay, gcs: GroundStation, sim_diag: dict[str, str], code: int
) -> dict[str, Any]:
    """The numbers the script prints (see the module docstring)."""
    t0, t1 = fuzz.t0, fuzz.t1
    failures = rec.get("node_failures") or []
    exit_codes = rec.get("nodes_exit_codes") or {}
    bad_exits = {n: c for n, c in exit_codes.items() if c not in (0, None)}
    crashes = len(failures) + len([n for n in bad_exits if n not in {f.get("node") for f in failures}])
    res: dict[str, Any] = {
        "graph_status": rec.get("status"),
        "launch_exit_status": code,
        "crashes": crashes,
        "node_failures": failures,
        "bad_exit_codes": bad_exits,
        "frames": fuzz.plan.frames,
        "datagrams": len(fuzz.plan.items),
        "frames_per_port": fuzz.plan.per_port,
        "fuzz_started": t0 is not None,
        "fuzz_completed": t1 is not None,
        "send_errors": fuzz.errors,
    }
    if t0 is None or t1 is None:
        res.update(acted_on=None, min_rate_per_s=None, altitude_lost_m=None, ok=False)
        return res
    acc_gcs = _int(sim_diag, "accepted_gcs")
    acc_off = _int(sim_diag, "accepted_offboard")
    offboard_extra = max(0, acc_off - len(relay.setpoint_t) - relay.commands)
    window = [(t, m, a) for t, m, a in gcs.states if t0 <= t <= t1 + 1.0]
    changes = sum(1 for _, m, a in window if (m, a) != ("OFFBOARD", True))
    acted = acc_gcs + offboard_extra + changes + fuzz.replies
    full = int((t1 - t0) // 1.0)
    bins = per_second(relay.setpoint_t, t0, t1)
    baseline = per_second(relay.setpoint_t, t0 - FUZZ_START_S, t0)
    # per second of sim time, by the setpoints' own stamps: what the control loop lives by (a machine
    # that runs the graph below real time lowers the wall rate, not this one)
    sim_s = [ms * 1e-3 for t, ms in zip(relay.setpoint_t, relay.setpoint_sim_ms, strict=True) if t0 <= t <= t1]
    sim_bins = per_second(sim_s, math.ceil(sim_s[0]), math.floor(sim_s[-1])) if len(sim_s) > 1 else [len(sim_s)]
    before = [a for t, a in gcs.altitude if t <= t0]
    during = [a for t, a in gcs.altitude if t0 <= t <= t1 + 1.0]
    alt0 = before[-1] if before else (during[0] if during else math.nan)
    lost = max(0.0, alt0 - min(during)) if during else math.nan
    rejected = {k.removeprefix("rejected_"): _int(sim_diag, k) for k in sorted(sim_diag) if k.startswith("rejected_")}
    res.update(
        duration_s=t1 - t0,
        datagrams_per_s=len(fuzz.plan.items) / max(t1 - t0, 1e-9),
        acted_on=acted,
        acted_on_detail={
            "sim_accepted_over_gcs_link": acc_gcs,
            "sim_accepted_offboard_beyond_bridge": offboard_extra,
            "mode_or_arming_changes_seen": changes,
            "datagrams_to_attackers": fuzz.replies,
            "datagrams_to_attackers_by_type": fuzz.reply_kinds,
        },
        min_rate_per_s=min(sim_bins),
        rate_per_sim_s=sim_bins,
        min_rate_per_wall_s=min(bins),
        mean_rate_per_s=float(np.mean(bins)),
        rate_per_s=bins,
        baseline_rate_per_s=baseline,
        full_seconds=full,
        altitude_at_start_m=alt0,
        altitude_min_m=min(during) if during else math.nan,
        altitude_lost_m=lost,
        sim_rejected=rejected,
        sim_limited_yaw_rate=_int(sim_diag, "limited_yaw_rate"),
        sim_mode_at_end=sim_diag.get("mode"),
        sim_real_time_factor=sim_diag.get("achieved_real_time_factor"),
        sim_failsafe_at_end=sim_diag.get("failsafe"),
    )
    res["ok"] = bool(crashes == 0 and acted == 0 and res["min_rate_per_s"] >= MIN_RATE_PER_S)
    return res


def run(frames: int, rate_hz: float, seed: int, *, bridge: bool, attackers: int = 4) -> tuple[int, dict[str, Any]]:
    """Fly the graph under the fuzz; (launcher exit status, results)."""
    plan = make_plan(frames, seed, bridge=bridge, attackers=attackers)  # before the graph: it takes seconds
    params = load_params()
    enc = generate_encounter(*ENCOUNTER, EncounterConfig.from_params(params["quadrotor_sim"]))
    fuzz_s = len(plan.items) / rate_hz
    bridge_port, sim_offboard, sim_gcs = free_udp_port(), free_udp_port(), free_udp_port()
    relay = Relay(bridge_port)
    gcs = GroundStation()
    fuzz = Fuzz(plan, gcs, {"offboard": sim_offboard, "gcs": sim_gcs, "bridge": bridge_port}, rate_hz, attackers)
    sim_diag: dict[str, str] = {}
    running_since: list[float] = []

    def on_spin(mon: Any, graph: Any) -> None:
        diag = mon.diagnostics.get("quadrotor_sim")
        if diag:
            sim_diag.clear()
            sim_diag.update(diag)
            if gcs.sim_port is None:
                gcs.sim_port = sim_gcs
        if not running_since and sim_diag.get("phase") == "running":
            running_since.append(time.monotonic())
        if running_since and not fuzz.started and time.monotonic() - running_since[0] >= FUZZ_START_S:
            fuzz.start()

    cfg = GraphConfig(
        encounter=enc,
        rate=1.0,
        duration_s=max(enc.duration_s, FUZZ_START_S + fuzz_s + 6.0),
        offboard_port=bridge_port,
        gcs_port=gcs.port,
        sim_overrides={"offboard_remote_port": relay.port, "offboard_local_port": sim_offboard,
                       "gcs_local_port": sim_gcs},
    )
    try:
        code, rec = run_graph(cfg, quiet=True, on_spin=on_spin)
    finally:
        fuzz.close()
        relay.close()
        gcs.close()
    return code, analyse(rec, fuzz, relay, gcs, sim_diag, code)


def print_report(res: dict[str, Any], out: Any = None) -> None:
    """The human-readable summary (see the module docstring)."""
    stream = out if out is not None else sys.stdout

    def p(line: str) -> None:
        print(line, file=stream)

    ports = ", ".join(f"{k} {v}" for k, v in res["frames_per_port"].items())
    if not res["fuzz_completed"]:
        p(f"mavlink fuzz: the fuzz did not {'complete' if res['fuzz_started'] else 'start'} "
          f"(graph status {res['graph_status']})")
    else:
        p(f"mavlink fuzz: {res['frames']} frames in {res['datagrams']} datagrams over {res['duration_s']:.1f} s "
          f"({res['datagrams_per_s']:.0f}/s; frames per port: {ports})")
    failures = ", ".join(f"{f.get('node')} {f.get('kind')}" for f in res["node_failures"]) or "none"
    p(f"  crashes:          {res['crashes']} (graph status {res['graph_status']}, launcher exit "
      f"{res['launch_exit_status']}; node failures: {failures}; bad exit codes: {res['bad_exit_codes'] or 'none'})")
    if not res["fuzz_completed"]:
        return
    d = res["acted_on_detail"]
    p(f"  frames acted on:  {res['acted_on']} (sim accepted over the GCS link {d['sim_accepted_over_gcs_link']}, "
      f"offboard beyond the bridge's {d['sim_accepted_offboard_beyond_bridge']}; mode/arming changes "
      f"{d['mode_or_arming_changes_seen']}; datagrams to attackers {d['datagrams_to_attackers']}"
      + (f" {d['datagrams_to_attackers_by_type']}" if d["datagrams_to_attackers"] else "") + ")")
    p(f"  setpoint rate:    min {res['min_rate_per_s']}/s of sim time {res['rate_per_sim_s']} (bridge -> sim on "
      f"the wire, target >= {MIN_RATE_PER_S}/s); per wall second min {res['min_rate_per_wall_s']}, mean "
      f"{res['mean_rate_per_s']:.1f} {res['rate_per_s']}, before the fuzz {res['baseline_rate_per_s']}; "
      f"sim real-time factor {res['sim_real_time_factor']}")
    p(f"  altitude lost:    {res['altitude_lost_m']:.3f} m ({res['altitude_at_start_m']:.3f} m at the fuzz start, "
      f"lowest {res['altitude_min_m']:.3f} m during it and 1 s after)")
    rej = ", ".join(f"{k}={v}" for k, v in res["sim_rejected"].items()) or "none"
    p(f"  sim rejected:     {rej}; yaw rate limited {res['sim_limited_yaw_rate']}; mode at the end "
      f"{res['sim_mode_at_end']} (failsafe {res['sim_failsafe_at_end']})")
    p(f"  result:           {'OK' if res['ok'] else 'FAILED'}")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m spiral_avoid.bench.mavlink_fuzz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"{QUICK_FRAMES} frames (CI) instead of {DEFAULT_FRAMES}")
    ap.add_argument("--frames", type=int, default=None, help=f"frames to send (default {DEFAULT_FRAMES})")
    ap.add_argument("--rate", type=float, default=None, help="datagrams a second (default 2000, --quick 1000)")
    ap.add_argument("--seed", type=int, default=1, help="fuzz seed (default 1)")
    ap.add_argument("--no-bridge", action="store_true", help="fuzz the simulator's ports only")
    ap.add_argument("--json", action="store_true", help="also print the results as one JSON line")
    args = ap.parse_args(argv)
    frames = args.frames if args.frames is not None else (QUICK_FRAMES if args.quick else DEFAULT_FRAMES)
    rate = args.rate if args.rate is not None else (QUICK_RATE_HZ if args.quick else DEFAULT_RATE_HZ)
    if not (frames > 0 and math.isfinite(rate) and 1.0 <= rate <= 50_000.0 and args.seed >= 0):
        print("mavlink_fuzz: --frames must be > 0, --rate within 1..50000, --seed >= 0", file=sys.stderr)
        return 2
    _code, res = run(frames, float(rate), int(args.seed), bridge=not args.no_bridge)
    print_report(res)
    if args.json:
        print(json.dumps(finite_or_none(res), default=str, allow_nan=False, sort_keys=True))
    sys.stdout.flush()
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())

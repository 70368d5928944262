"""Graph tests (tier 3): ``spiral-avoid-launch`` flies a seeded encounter through all six node processes
over real DDS and UDP MAVLink, and agrees with the in-process loop; stopping leaves no process behind.

Agreement and its tolerance. The graph runs the same plant, camera and noise streams as
``EncounterRunner`` (same seeds, same number of draws), so the camera frames are identical and so,
up to which telemetry sample feature_ingest pairs with a frame, are the features, the first
detection and the decision; what differs is timing. In-process, the command computed from the state at
``t_k`` flies over ``[t_k, t_k+1]``; in the graph the supervisor's timer fires on the same ``/clock``
as the VPC's and waits (up to half a period of wall time) for the VPC output of its own step, so it
normally flies the same command, but a VPC output that comes too late, or DDS/UDP latency on a
busy CPU, can add a period now and then: 0-3 extra control periods (up to 75 ms) of command
latency at worst. The test first checks, in-process, that this encounter is insensitive to that: with
+25, +50 and +75 ms of transport delay in the plant the outcome, the branch and k_s stay put and the
minimum range moves by less than ``MIN_RANGE_TOL_M / 2`` (measured: 0.017 m and 0.025 s at +75 ms).
The graph must then match the undelayed in-process run with the same decision branch and the same
``k_d``, the minimum range within ``MIN_RANGE_TOL_M`` = 0.1 m and k_s within ``K_S_TOL_S`` = 0.5 s
(20 control periods). The graph also differs in ways a plant delay does not model: the VPC node
extrapolates the last 10 Hz features linearly to each 40 Hz tick where the in-process loop asks the
rate filter, and on a loaded machine a VPC output now and then arrives too late and the supervisor
flies one period of regular control instead. The VPC's command is often saturated (+-10 deg/s), so
such differences can flip a turn for a few periods and move k_s, the first step after k_d with J_psi* below
epsilon, by several periods. Measured over repeated runs at rate 1 on this 2-core machine (load
average 2-7 from other jobs): before the supervisor waited for the VPC output of its own step,
minimum range 0.734-0.748 m vs 0.742 m in-process and k_s 3.025-3.25 s vs 3.0 s; with the lock
step, 0.74225-0.74231 m and k_s = 3.0 s in every run (4 runs, load average 2-4). The tolerances
keep the margin of the former (about three and two times its deviations), for a loaded machine;
0.1 m is also far from deciding "collision" (the minimum range is 0.49 m above the 0.25 m
collision radius).

Rate: the six Python nodes take about 0.8 of a core per unit of real-time factor together
(``python -m spiral_avoid.bench.graph``), so on this 2-core machine rate 4-8 is out of reach (the
sim overruns, the VPC misses ticks and the outcome changes), and even at rate 2, with other jobs
running, runs were seen 0.36 m and 0.5 s away from the in-process result; rate 1, the real-time
operating point, keeps the agreement above and takes about 30 s of wall time.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from procfs import proc_stats

from spiral_avoid.campaign.encounter_run import EncounterRunner
from spiral_avoid.core.params import load_params
from spiral_avoid.nodes.realtime import GRAPH_PRIORITIES
from spiral_avoid.sim.encounters import EncounterConfig, generate_encounter

ROOT = Path(__file__).resolve().parents[1]
KIND, SEED = "collision", 150  # t_cpa 10.1 s, r0 1.0 m: 25 s of sim time, about 30 s of wall time at rate 1
RATE = 1.0
MIN_RANGE_TOL_M = 0.1
K_S_TOL_S = 0.5


def domain_id() -> int:
    """A domain for the launched graph that differs from this test process's own."""
    own = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
    return 1 + (own + 50) % 100


def launcher(*args: str) -> list[str]:
    return [sys.executable, "-m", "spiral_avoid.launch", "--domain-id", str(domain_id()), *args]


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), *[p for p in e.get("PYTHONPATH", "").split(os.pathsep) if p]])
    return e


def alive(pid: int) -> bool:
    """True if ``pid`` exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def processes_in_groups(pgids: set[int]) -> list[int]:
    """Live processes whose process group is one of ``pgids`` (a node's own children would be there)."""
    return [pid for pid, fields in proc_stats() if int(fields[2]) in pgids and fields[0] != "Z"]


def in_process_reference() -> Any:
    params = load_params()
    enc = generate_encounter(KIND, SEED, EncounterConfig.from_params(params["quadrotor_sim"]))
    ref = EncounterRunner(params).run(enc)
    for extra in (0.025, 0.05, 0.075):
        delayed = {k: dict(v) for k, v in params.items()}
        delayed["quadrotor_sim"]["thrust_delay_s"] += extra
        delayed["quadrotor_sim"]["yaw_rate_cmd_delay_s"] += extra
        d = EncounterRunner(delayed).run(enc)
        assert (d.outcome, d.decision_branch) == (ref.outcome, ref.decision_branch), (
            f"precondition: encounter {KIND}/{SEED} is not robust to +{extra * 1e3:.0f} ms of latency in-process "
            f"({d.outcome}, {d.decision_branch} vs {ref.outcome}, {ref.decision_branch}); pick another seed"
        )
        assert abs(d.min_range_m - ref.min_range_m) < MIN_RANGE_TOL_M / 2, (extra, d.min_range_m, ref.min_range_m)
        assert d.k_s_s is not None and ref.k_s_s is not None and abs(d.k_s_s - ref.k_s_s) < K_S_TOL_S
    return enc, ref


def _can_use_fifo() -> bool:
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


class GroundStation:
    """A pymavlink ground station (``udpin``) collecting COLLISION and STATUSTEXT in a thread."""

    def __init__(self) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
        self.port = int(self.conn.port.getsockname()[1])
        self.collisions: list[Any] = []
        self.texts: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(type=["COLLISION", "STATUSTEXT"], blocking=True, timeout=0.2)
            if msg is None or msg.get_srcComponent() != 191:  # the companion's, routed by the autopilot
                continue
            if msg.get_type() == "COLLISION":
                self.collisions.append(msg)
            else:
                self.texts.append(str(msg.text))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()


@pytest.mark.parametrize(
    "realtime",
    [False, pytest.param(True, marks=pytest.mark.skipif(not _can_use_fifo(), reason="SCHED_FIFO not permitted"))],
    ids=["normal-scheduling", "realtime"],
)
def test_the_graph_flies_the_encounter_like_the_in_process_loop(tmp_path: Path, realtime: bool) -> None:
    enc, ref = in_process_reference()
    assert ref.outcome == "successful", ref
    gcs = GroundStation()
    try:
        proc = run_graph(tmp_path, realtime, gcs.port)
    finally:
        gcs.close()
    check_graph_flight(proc, enc, ref, realtime)
    # The avoidance was reported to the autopilot, which routed it to the ground station: COLLISION
    # (threat HIGH) at once and every second while avoiding, then threat NONE; the decision in words.
    rec = json.loads(proc.stdout.strip().splitlines()[-1])
    high = [m for m in gcs.collisions if m.threat_level == 2]
    avoiding_s = rec["k_s_s"] - rec["k_d_s"]
    assert abs(len(high) - (math.floor(avoiding_s) + 1)) <= 1, (len(high), avoiding_s)
    assert all(m.action == 2 and m.id == 1 and math.isnan(m.horizontal_minimum_delta) for m in high)
    assert gcs.collisions[-1].threat_level == 0 and gcs.collisions[-1].action == 0
    assert f"Avoiding: {rec['decision']['branch']}" in gcs.texts, gcs.texts
    assert gcs.texts[-1] == "Traffic avoided, regular flight", gcs.texts


def run_graph(tmp_path: Path, realtime: bool, gcs_port: int) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        launcher(
            *(["--realtime"] if realtime else []),
            "--gcs-port",
            str(gcs_port),
            "--encounter",
            KIND,
            "--seed",
            str(SEED),
            "--rate",
            str(RATE),
            "--json",
            "--quiet",
            "--log-dir",
            str(tmp_path),
        ),
        capture_output=True,
        text=True,
        timeout=180,
        env=env(),
        cwd=ROOT,
    )


def check_graph_flight(proc: subprocess.CompletedProcess[str], enc: Any, ref: Any, realtime: bool) -> None:
    """The launcher's outcome record agrees with the in-process loop's (see the module docstring)."""
    assert proc.stdout.strip(), proc.stderr
    rec = json.loads(proc.stdout.strip().splitlines()[-1])
    context = f"graph: {json.dumps({k: rec[k] for k in ('status', 'sim', 'log_dir')})}\nstderr:\n{proc.stderr[-3000:]}"
    assert proc.returncode == 0, context
    assert rec["status"] == "finished" and all(c == 0 for c in rec["nodes_exit_codes"].values()), context
    assert set(rec["nodes_exit_codes"]) == {
        "quadrotor_sim",
        "mavlink_bridge",
        "feature_ingest",
        "avoidance_decision",
        "vpc_controller",
        "resolution_supervisor",
    }
    assert rec["encounter"] == enc.to_dict()
    # The graph really flew offboard: the encounter started once OFFBOARD engaged, every step on setpoints.
    assert rec["sim"]["start_reason"] == "armed in OFFBOARD", context
    assert rec["sim"]["steps_own_controller"] == "0", context
    # Outcome: no collision, the stopping criterion fired, and it agrees with the in-process run.
    assert rec["collision"] is False and rec["outcome"] == "successful", context
    assert rec["k_s_s"] is not None, context
    assert rec["decision"]["branch"] == ref.decision_branch, context
    assert rec["k_d_s"] == pytest.approx(ref.k_d_s, abs=1e-9), context
    assert abs(rec["min_range_m"] - ref.min_range_m) < MIN_RANGE_TOL_M, (rec["min_range_m"], ref.min_range_m, context)
    assert abs(rec["k_s_s"] - ref.k_s_s) < K_S_TOL_S, (rec["k_s_s"], ref.k_s_s, context)
    # Each 40 Hz loop reported its own timing (over its life: the encounter's instants and more),
    # and every node ran under the scheduling asked for.
    steps = round(rec["duration_s"] / 0.025)
    assert set(rec["loop_timing"]) == {"quadrotor_sim", "vpc_controller", "resolution_supervisor", "mavlink_bridge"}
    for node, lt in rec["loop_timing"].items():
        assert int(lt["loop_intervals"]) >= steps - 40 * RATE, (node, lt)  # reports come once a wall second
        assert float(lt["loop_jitter_p50_ms"]) <= float(lt["loop_jitter_p99_ms"]) <= float(lt["loop_jitter_max_ms"])
    assert rec["realtime"] is realtime
    if realtime:
        assert {n: s.split(" (")[0] for n, s in rec["nodes_scheduling"].items()} == {
            n: f"SCHED_FIFO priority {p}" for n, p in GRAPH_PRIORITIES.items()
        }, rec["nodes_scheduling"]
    else:
        assert set(rec["nodes_scheduling"].values()) == {"normal scheduling"}, rec["nodes_scheduling"]


class Launch:
    """The launcher as a subprocess, with its stderr collected by a thread."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            launcher(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env(), cwd=ROOT
        )
        self.err: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.err.append(line)

    def wait_for(self, pattern: str, timeout_s: float) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in list(self.err):
                m = re.search(pattern, line)
                if m:
                    return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"launcher never printed {pattern!r}:\n{''.join(self.err)}")

    def children(self) -> dict[str, int]:
        line = self.wait_for(r"started .*\(pid \d+\)", 30.0).string
        return {name: int(pid) for name, pid in re.findall(r"(\w+) \(pid (\d+)\)", line)}

    def log_dir(self) -> Path:
        return Path(self.wait_for(r"logs (\S+)", 30.0).group(1))

    def wait_encounter_started(self, timeout_s: float = 60.0) -> None:
        log = self.log_dir() / "quadrotor_sim.log"
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with contextlib.suppress(OSError):
                if "encounter starts" in log.read_text():
                    return
            assert self.proc.poll() is None, "".join(self.err)
            time.sleep(0.05)
        raise AssertionError(f"the encounter did not start:\n{''.join(self.err)}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_interrupting_the_launcher_stops_every_node_and_leaves_no_orphans(sig: signal.Signals, tmp_path: Path) -> None:
    """SIGINT / SIGTERM: the launcher stops its children itself. SIGKILL: it cannot, and the kernel's
    parent-death signal (PR_SET_PDEATHSIG = SIGTERM, set for every child) stops them instead."""
    run = Launch("--seed", str(SEED), "--rate", "1", "--duration", "600", "--log-dir", str(tmp_path))
    kids: dict[str, int] = {}
    try:
        kids = run.children()
        assert len(kids) == 6
        run.wait_encounter_started()
        assert all(alive(p) for p in kids.values())
        run.proc.send_signal(sig)
        code = run.proc.wait(timeout=40)
        assert code == {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGKILL: -9}[sig], "".join(run.err)
        deadline = time.monotonic() + 20.0
        while any(alive(p) for p in kids.values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [n for n, p in kids.items() if alive(p)], "".join(run.err)
        assert processes_in_groups(set(kids.values())) == []
    finally:
        run.kill()
        for p in kids.values():
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p, signal.SIGKILL)


def test_with_stop_on_node_failure_a_node_that_dies_fails_the_launch_and_the_rest_are_stopped(tmp_path: Path) -> None:
    run = Launch(
        "--seed", str(SEED), "--rate", "1", "--duration", "600", "--json", "--quiet", "--log-dir", str(tmp_path),
        "--stop-on-node-failure",
    )
    try:
        kids = run.children()
        run.wait_encounter_started()
        os.kill(kids["vpc_controller"], signal.SIGKILL)
        assert run.proc.wait(timeout=40) == 1, "".join(run.err)
        assert run.proc.stdout is not None
        out = run.proc.stdout.read()
        rec = json.loads(out.strip().splitlines()[-1])
        assert rec["status"] == "node_died"
        assert rec["nodes_exit_codes"]["vpc_controller"] == -signal.SIGKILL
        assert all(c == 0 for n, c in rec["nodes_exit_codes"].items() if n != "vpc_controller"), (
            rec["nodes_exit_codes"], "".join(run.err)[-3000:])
        assert [(f["node"], f["kind"], f["signal"]) for f in rec["node_failures"]] == [
            ("vpc_controller", "died", "SIGKILL")]
        assert not [n for n, p in kids.items() if alive(p)]
    finally:
        run.kill()


FAIL_DURATION_S = 4.0
"""Encounter time flown when a node fails mid-avoidance: k_d = 1.1 s and k_s = 2.15 s in-process, the
failure lands about 0.1-0.3 s after k_d, and regular control then flies for more than 2 s."""


def wait_for_log(path: Path, text: str, run: Launch, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError):
            if text in path.read_text():
                return
        assert run.proc.poll() is None, "".join(run.err)
        time.sleep(0.02)
    raise AssertionError(f"{path.name} never logged {text!r}:\n{''.join(run.err)}")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP], ids=["killed", "stopped"])
def test_a_vpc_controller_that_dies_or_hangs_mid_avoidance_leaves_regular_control_and_the_flight_goes_on(
        sig: signal.Signals, tmp_path: Path) -> None:
    """Fail-operational: SIGKILL / SIGSTOP of vpc_controller once avoiding. The launcher reports it and keeps
    the flight going to its end; the supervisor flies regular control at most 3 control periods after the
    node's last output and reports the loss of its heartbeat within 0.5 s; the outcome names the node, when,
    and what took over; the vehicle stays offboard on the supervisor's setpoints and loses < 0.5 m of height."""
    run = Launch("--seed", str(SEED), "--rate", "1", "--duration", str(FAIL_DURATION_S), "--json", "--quiet",
                 "--log-dir", str(tmp_path))
    pid = 0
    try:
        kids = run.children()
        pid = kids["vpc_controller"]
        wait_for_log(tmp_path / "resolution_supervisor.log", "mode: avoiding", run)
        time.sleep(0.25)  # the fault lands some 10 steps into the avoidance (the checks below hold for any time)
        os.kill(pid, sig)
        code = run.proc.wait(timeout=120)
        assert run.proc.stdout is not None
        rec = json.loads(run.proc.stdout.read().strip().splitlines()[-1])
        shown = {k: rec[k] for k in ("status", "nodes_exit_codes", "node_failures", "sim")}
        context = f"{json.dumps(shown)}\n{''.join(run.err)[-3000:]}"
        assert code == 1 and rec["status"] == "degraded", context  # flown to its end, not clean
        assert rec["sim"]["phase"] == "finished" and rec["duration_s"] == FAIL_DURATION_S, context
        assert rec["sim"]["steps_own_controller"] == "0", context  # offboard on the supervisor's setpoints throughout
        assert all(c == 0 for n, c in rec["nodes_exit_codes"].items() if n != "vpc_controller"), context
        (f,) = rec["node_failures"]
        assert f["node"] == "vpc_controller", context
        if sig == signal.SIGKILL:
            assert (f["kind"], f["signal"], rec["nodes_exit_codes"]["vpc_controller"]) == ("died", "SIGKILL", -9)
        else:
            assert f["kind"] == "hung" and "stopped" in f["how"], context
        assert rec["k_d_s"] is not None and rec["k_d_s"] <= f["encounter_time_s"] < FAIL_DURATION_S, context
        # Regular control within 3 control periods of its last output; its heartbeat loss seen within 0.5 s.
        assert f["last_output_s"] is not None and f["regular_since_s"] is not None, context
        assert f["last_output_s"] > rec["k_d_s"], context  # it had been flying the VPC's commands: mid-avoidance
        assert 0.0 < f["regular_since_s"] - f["last_output_s"] <= 3 * 0.025 + 1e-6, context
        assert f["detected_s"] is not None and f["detected_s"] - f["last_output_s"] <= 0.5, context
        assert f["took_over"].startswith("regular control by resolution_supervisor from t="), context
        assert rec["k_s_s"] is None, context  # avoidance never resumed: the supervisor kept regular control
        assert f["altitude_loss_m"] is not None and f["altitude_loss_m"] < 0.5, context
        assert "node vpc_controller" in "".join(run.err) and "the flight goes on" in "".join(run.err)
        assert not [n for n, p in kids.items() if alive(p)]
    finally:
        run.kill()
        if pid:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)


def test_a_dead_supervisor_lets_the_autopilot_fail_safe_to_hold_within_1_2_s(tmp_path: Path) -> None:
    """Fail-operational, the documented answer for the supervisor itself: the bridge stops streaming once
    its setpoint input is stale, never repeating it, so the autopilot's offboard-loss failsafe (PX4's
    COM_OF_LOSS_T = 1 s) switches to HOLD within 1.2 s of the last setpoint it received, and holds the
    height; the launcher reports the failure and what took over, and flies the run to its end."""
    run = Launch("--seed", str(SEED), "--rate", "1", "--duration", str(FAIL_DURATION_S), "--json", "--quiet",
                 "--log-dir", str(tmp_path))
    pid = 0
    try:
        kids = run.children()
        pid = kids["resolution_supervisor"]
        wait_for_log(tmp_path / "resolution_supervisor.log", "mode: avoiding", run)
        time.sleep(0.25)
        os.kill(pid, signal.SIGKILL)
        code = run.proc.wait(timeout=120)
        assert run.proc.stdout is not None
        rec = json.loads(run.proc.stdout.read().strip().splitlines()[-1])
        shown = {k: rec[k] for k in ("status", "nodes_exit_codes", "node_failures", "sim")}
        context = f"{json.dumps(shown)}\n{''.join(run.err)[-3000:]}"
        assert code == 1 and rec["status"] == "degraded", context
        assert rec["sim"]["phase"] == "finished", context
        (f,) = rec["node_failures"]
        assert (f["node"], f["kind"], f["signal"]) == ("resolution_supervisor", "died", "SIGKILL"), context
        assert f["took_over"].startswith("the autopilot's offboard-loss failsafe"), context
        sim = rec["sim"]
        assert (sim["mode"], sim["failsafe"]) == ("HOLD", "true"), context
        assert 1.0 < float(sim["failsafe_at_s"]) - float(sim["last_setpoint_s"]) <= 1.2, context
        assert f["altitude_loss_m"] is not None and f["altitude_loss_m"] < 0.5, context
    finally:
        run.kill()
        if pid:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)

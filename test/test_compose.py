"""Composition (issue 10): several nodes in one process (``spiral_avoid.nodes.container``) and the
launcher's ``--compose``.

The container is checked as a real process (parameters applied per node name by rcl, a bad parameter
refused in one line, SIGTERM a clean stop) and its callback-failure policy on a real executor; the
composed graph flies the encounter of ``test_launch_graph.py`` with the same tolerances, and a killed
container is reported for each node it ran.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import node_harness  # noqa: F401  (a ROS domain of this test process's own, inherited by the children)
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from test_launch_graph import KIND, SEED, Launch, check_graph_flight, env, in_process_reference, launcher

from spiral_avoid.launcher.config import COMPOSE_PRESETS
from spiral_avoid.nodes import container

ROOT = Path(__file__).resolve().parents[1]
AVOIDANCE = ("feature_ingest", "avoidance_decision", "vpc_controller", "resolution_supervisor")
CONTAINER_CMD = [sys.executable, "-m", "spiral_avoid.nodes.container"]


def run_container(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CONTAINER_CMD, *args], capture_output=True, text=True, timeout=timeout, env=env(),
                          cwd=ROOT)


def test_parameter_files_and_node_scoped_rules_reach_each_node_by_its_name(tmp_path: Path) -> None:
    """One set of ROS arguments for two nodes: rcl gives each its own file section and ``-p node:key``."""
    params = tmp_path / "p.yaml"
    params.write_text("feature_ingest:\n  ros__parameters:\n    diagnostics_period_s: 0.3\n"
                      "avoidance_decision:\n  ros__parameters:\n    diagnostics_period_s: 0.7\n")
    script = textwrap.dedent(f"""
        import rclpy
        from spiral_avoid.nodes import container as c
        rclpy.init(args=["x", "--ros-args", "--params-file", {str(params)!r},
                         "-p", "feature_ingest:diagnostics_period_s:=0.4", "-p", "use_sim_time:=true"])
        nodes = []
        for n in ("feature_ingest", "avoidance_decision"):
            c.build_node(n, nodes)
        for n in nodes:
            print(n.get_name(), n.get_parameter("diagnostics_period_s").value, n.get_parameter("use_sim_time").value)
        c.destroy(nodes)
        rclpy.shutdown()
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, env=env(),
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split("\n")[:2] == ["feature_ingest 0.4 True", "avoidance_decision 0.7 True"], proc.stdout


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--nodes", "feature_ingest,avoidance_decision", "--ros-args", "-p", "avoidance_decision:bogus:=1.0"],
         "[ERROR] avoidance_decision: unknown parameter 'bogus'"),
        (["--nodes", "feature_ingest,avoidance_decision", "--ros-args", "-p", "avoidance_decision:horizon:=3"],
         "[ERROR] avoidance_decision: unknown parameter 'horizon'"),
        (["--nodes", "feature_ingest,nope"], "[ERROR] spiral_avoid_container: --nodes: unknown node 'nope'"),
        (["--nodes", "vpc_controller,vpc_controller"], "node 'vpc_controller' given more than once"),
        (["--nodes", "feature_ingest", "--executor", "fast"], "argument --executor: invalid choice"),
        (["--nodes", "feature_ingest", "--ros-args", "--bogus"], "unknown ROS arguments: --bogus"),
    ],
    ids=["unknown-key-of-one-node", "key-of-another-node", "unknown-node", "repeated-node", "executor", "ros-args"],
)
def test_a_bad_argument_or_parameter_is_one_line_and_exit_2(args: list[str], expected: str) -> None:
    proc = run_container(*args)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and expected in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def reporting(names: set[str], proc: subprocess.Popen[str], timeout_s: float = 60.0) -> set[str]:
    """The node names in ``names`` seen on /diagnostics before the deadline (or until ``proc`` exits)."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    seen: set[str] = set()
    try:
        probe = rclpy.create_node("compose_probe", context=ctx)
        probe.create_subscription(DiagnosticArray, "/diagnostics",
                                  lambda m: seen.update(s.name for s in m.status), 50)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(probe)
        deadline = time.monotonic() + timeout_s
        while not names <= seen and time.monotonic() < deadline and proc.poll() is None:
            ex.spin_once(timeout_sec=0.1)
        probe.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
    return seen & names


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.parametrize("executor", ["single", "multi"])
def test_a_signal_stops_every_node_cleanly(sig: signal.Signals, executor: str) -> None:
    names = {"feature_ingest", "avoidance_decision"}
    proc = subprocess.Popen([*CONTAINER_CMD, "--nodes", ",".join(sorted(names)), "--executor", executor],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env(), cwd=ROOT)
    try:
        assert reporting(names, proc) == names  # both nodes up and spinning in the one process
        proc.send_signal(sig)
        _out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
        assert "Traceback" not in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_callback_that_raises_stops_the_container_and_names_the_node(capsys: pytest.CaptureFixture[str]) -> None:
    """The container's policy: one failure domain; the exception is logged with the node it came from and
    every node stops (status 1), instead of the others running on without it."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        class Faulty(Node):  # like the graph's nodes: the callback is a method of the node
            def __init__(self) -> None:
                super().__init__("faulty", context=ctx)
                self.create_timer(0.05, self.tick)

            def tick(self) -> None:
                raise ZeroDivisionError("boom")

        ok = rclpy.create_node("steady", context=ctx)
        ok.create_timer(0.01, lambda: None)
        bad = Faulty()
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(ok)
        ex.add_node(bad)
        t0 = time.monotonic()
        assert container.spin(ex, [ok, bad]) == container.CALLBACK_FAILED_EXIT
        assert time.monotonic() - t0 < 5.0
        err = capsys.readouterr().err
        assert "a callback of node faulty raised ZeroDivisionError: boom" in err, err
        assert "stopping every node of this container (steady, faulty)" in err, err
        ok.destroy_node()
        bad.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_raising_node_finds_the_node_whose_method_raised() -> None:
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        a = rclpy.create_node("a_node", context=ctx)
        b = rclpy.create_node("b_node", context=ctx)
        try:
            b.get_parameter("no_such")  # raises inside a method of b
        except Exception as exc:
            assert container.raising_node(exc.__traceback__, [a, b]) == "b_node"
        else:
            raise AssertionError("expected an exception")
        assert container.raising_node(None, [a, b]) == "unknown"
        a.destroy_node()
        b.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


# --- the composed graph (tier 3) -------------------------------------------------------------------


IN_PROCESS = {
    "avoidance": ["/avoidance/features", "/vpc/output"],
    "all": ["/avoidance/features", "/camera/angular_size", "/camera/bearing", "/setpoint/active",
            "/vehicle/attitude", "/vehicle/velocity", "/vpc/output"],
}
"""What each grouping delivers in-process (spiral_avoid.nodes.intra_process): a stream topic whose publisher is
a member (the latched ones, reference, decision and mode, stay on DDS)."""


@pytest.mark.parametrize("spec", list(IN_PROCESS))
def test_composed_nodes_fly_the_encounter_like_the_in_process_loop(tmp_path: Path, spec: str) -> None:
    """``--compose avoidance`` and ``all``: the graph's outcome agrees with the in-process loop as the
    separate-process graph must (test_launch_graph's check: branch, k_d, minimum range and k_s within its
    tolerances), with the topics between members delivered in-process."""
    enc, ref = in_process_reference()
    proc = subprocess.run(
        launcher("--compose", spec, "--encounter", KIND, "--seed", str(SEED), "--rate", "1", "--json",
                 "--quiet", "--log-dir", str(tmp_path)),
        capture_output=True, text=True, timeout=85, env=env(), cwd=ROOT,
    )
    check_graph_flight(proc, enc, ref, False)
    label = "+".join(COMPOSE_PRESETS[spec][0])
    assert re.search(rf"{re.escape(label)} \(pid \d+\)", proc.stderr), proc.stderr[-2000:]
    log = (tmp_path / f"{label}.log").read_text()
    assert not (tmp_path / "vpc_controller.log").exists()
    assert f"in-process delivery (DDS still carries them out): {', '.join(IN_PROCESS[spec])}" in log, log[-3000:]


def test_a_killed_container_is_reported_dead_for_each_of_its_nodes(tmp_path: Path) -> None:
    run = Launch("--compose", "avoidance", "--seed", str(SEED), "--rate", "1", "--duration", "600", "--json",
                 "--quiet", "--log-dir", str(tmp_path), "--stop-on-node-failure")
    pid = 0
    try:
        label = "+".join(AVOIDANCE)
        pid = int(run.wait_for(rf"{re.escape(label)} \(pid (\d+)\)", 30.0).group(1))
        run.wait_encounter_started()
        os.kill(pid, signal.SIGKILL)
        assert run.proc.wait(timeout=40) == 1, "".join(run.err)
        assert run.proc.stdout is not None
        rec = json.loads(run.proc.stdout.read().strip().splitlines()[-1])
        assert rec["status"] == "node_died", rec["status"]
        assert sorted((f["node"], f["kind"], f["signal"]) for f in rec["node_failures"]) == sorted(
            (n, "died", "SIGKILL") for n in AVOIDANCE), rec["node_failures"]
        assert {n: rec["nodes_exit_codes"][n] for n in AVOIDANCE} == dict.fromkeys(AVOIDANCE, -9)
        assert rec["nodes_exit_codes"]["quadrotor_sim"] == 0 and rec["nodes_exit_codes"]["mavlink_bridge"] == 0
        err = "".join(run.err)
        assert all(f"node {n} died (killed by SIGKILL)" in err for n in AVOIDANCE), err[-3000:]
    finally:
        run.kill()
        if pid:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)

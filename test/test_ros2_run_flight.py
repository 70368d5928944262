"""The README's `ros2 run` recipe flies exactly the launcher's encounter: the executables of a real
colcon install (`make build`), started one by one as the README says, decide as the launcher's graph
does, at the same k_d, and stop at the same k_s (to the two control steps graph runs vary by)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import node_harness  # noqa: F401  (a ROS domain of this test process; the children inherit it)
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from node_harness import Harness, node_status, status_value

from spiral_avoid.bags.replay import main as replay_main
from spiral_avoid.launch import free_udp_port
from spiral_avoid.nodes import topics

ROOT = Path(__file__).resolve().parents[1]
SEED, DURATION_S, DT = 150, 4.0, 0.025
AVOIDANCE = ("feature_ingest", "avoidance_decision", "vpc_controller", "resolution_supervisor")


def installed_env(install: Path) -> dict[str, str]:
    """The environment `source install/setup.bash` gives, on top of this test's ROS domain settings."""
    keep = {k: os.environ[k] for k in ("HOME", "ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE") if k in os.environ}
    out = subprocess.run(["bash", "-c", f"source {install / 'setup.bash'} && env -0"], capture_output=True,
                         timeout=60, env={"PATH": "/usr/bin:/bin", **keep}, check=True).stdout
    return dict(item.split("=", 1) for item in out.decode().split("\0") if "=" in item)


def test_nodes_started_one_by_one_fly_the_launchers_encounter(tmp_path: Path) -> None:
    made = subprocess.run(["make", "-C", str(ROOT), "build", f"BUILD_BASE={tmp_path / 'build'}",
                           f"INSTALL_BASE={tmp_path / 'install'}"], capture_output=True, text=True, timeout=300)
    assert made.returncode == 0, made.stdout + made.stderr
    install = tmp_path / "install"
    exe = install / "spiral_avoid" / "lib" / "spiral_avoid"
    params = install / "spiral_avoid" / "share" / "spiral_avoid" / "params" / "spiral_avoid.yaml"
    env = installed_env(install)
    port = free_udp_port()  # instead of PX4's 14540, so a parallel run cannot take it
    waited = ",".join([*AVOIDANCE, "mavlink_bridge"])
    sim = {"encounter_kind": "collision", "seed": SEED, "duration_s": DURATION_S, "wait_for_nodes": waited,
           "offboard_remote_port": port, "gcs_remote_port": 0}
    sim_args = [a for k, v in sim.items() for a in ("-p", f"quadrotor_sim:{k}:={v}")]  # the README's recipe
    commands = {
        "recorder": [str(exe / "recorder"), "--out", str(tmp_path / "bag"), "--all", "--use-sim-time"],
        "quadrotor_sim": [str(exe / "quadrotor_sim"), "--ros-args", "--params-file", str(params), *sim_args],
        "mavlink_bridge": [str(exe / "mavlink_bridge"), "--ros-args", "--params-file", str(params),
                           "-p", "use_sim_time:=true", "-p", f"mavlink_bridge:listen_port:={port}"],
        **{n: [str(exe / n), "--ros-args", "--params-file", str(params), "-p", "use_sim_time:=true"]
           for n in AVOIDANCE},
    }
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        with Harness() as h:
            diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
            for name, cmd in commands.items():
                # stderr to a file: a pipe no one reads fills up (64 KiB) and blocks the node's logging
                with (tmp_path / f"{name}.stderr").open("wb") as err:
                    procs[name] = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=err,
                                                   start_new_session=True)

            def finished() -> bool:
                dead = [n for n, p in procs.items() if p.poll() is not None]
                assert not dead, f"{dead} exited early"
                return status_value(node_status(diags, "quadrotor_sim"), "phase") == "finished"

            assert h.spin_until(finished, 150.0), status_value(node_status(diags, "quadrotor_sim"), "phase")
    finally:
        for p in procs.values():  # the recorder last closes the bag: all get SIGINT, then are awaited
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for name, p in procs.items():
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                err = (tmp_path / f"{name}.stderr").read_text(errors="replace")  # a stop stuck 10 s dumps stacks
                pytest.fail(f"{name} did not stop on SIGINT; its stderr ends:\n{err[-6000:]}")
    assert replay_main([str(tmp_path / "bag"), "--no-bag", "--report", str(tmp_path / "r.json")]) in (0, 1)
    by_hand = json.loads((tmp_path / "r.json").read_text())["recorded"]
    launched = subprocess.run(
        [sys.executable, "-m", "spiral_avoid.launch", "--encounter", "collision", "--seed", str(SEED), "--duration",
         str(DURATION_S), "--json", "--quiet", "--log-dir", str(tmp_path / "launch")],
        capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert launched.returncode == 0, launched.stderr[-3000:]
    outcome = json.loads(launched.stdout.strip().splitlines()[-1])
    assert by_hand["decision"] == outcome["decision"]["branch"], (by_hand, outcome["decision"])
    assert by_hand["k_d_s"] == pytest.approx(outcome["k_d_s"], abs=1e-9)
    assert by_hand["k_s_s"] is not None and outcome["k_s_s"] is not None
    assert abs(by_hand["k_s_s"] - outcome["k_s_s"]) <= 2 * DT + 1e-9
